"""seqil's ``rougeL`` evaluate module (a package, so that wheels ship its script)."""
