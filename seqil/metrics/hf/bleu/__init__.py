"""seqil's ``bleu`` evaluate module (a package, so that wheels ship its script)."""
