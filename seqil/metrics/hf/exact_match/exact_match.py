"""seqil's ``exact_match`` metric as an ``evaluate`` module: ``evaluate.load(<this folder>)``.

Its scores are ``get_metric("exact_match").compute``'s; see seqil/metrics/hf/module.py.
"""

import evaluate

from seqil.metrics.hf.module import SeqilEvaluateMetric


class SeqilExactMatch(SeqilEvaluateMetric, evaluate.Metric):
    metric_name = "exact_match"
