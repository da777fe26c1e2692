"""seqil's ``exact_match`` evaluate module (a package, so that wheels ship its script)."""
