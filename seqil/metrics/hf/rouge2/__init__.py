"""seqil's ``rouge2`` evaluate module (a package, so that wheels ship its script)."""
