"""seqil's ``span_margin`` evaluate module (a package, so that wheels ship its script)."""
