"""seqil's ``chrf`` metric as an ``evaluate`` module: ``evaluate.load(<this folder>)``.

Its scores are ``get_metric("chrf").compute``'s; see seqil/metrics/hf/module.py.
"""

import evaluate

from seqil.metrics.hf.module import SeqilEvaluateMetric


class SeqilChrf(SeqilEvaluateMetric, evaluate.Metric):
    metric_name = "chrf"
