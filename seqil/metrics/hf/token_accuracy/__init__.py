"""seqil's ``token_accuracy`` evaluate module (a package, so that wheels ship its script)."""
