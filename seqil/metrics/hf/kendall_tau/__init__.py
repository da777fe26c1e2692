"""seqil's ``kendall_tau`` evaluate module (a package, so that wheels ship its script)."""
