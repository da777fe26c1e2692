"""seqil's ``gleu`` evaluate module (a package, so that wheels ship its script)."""
