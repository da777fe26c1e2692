"""seqil's ``rouge1`` evaluate module (a package, so that wheels ship its script)."""
