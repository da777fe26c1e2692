"""seqil's ``span_f1`` evaluate module (a package, so that wheels ship its script)."""
