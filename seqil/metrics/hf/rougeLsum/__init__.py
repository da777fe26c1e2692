"""seqil's ``rougeLsum`` evaluate module (a package, so that wheels ship its script)."""
