"""seqil's ``chrf`` evaluate module (a package, so that wheels ship its script)."""
