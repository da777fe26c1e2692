"""seqil's ``rougeLsum`` metric as an ``evaluate`` module: ``evaluate.load(<this folder>)``.

Its scores are ``get_metric("rougeLsum").compute``'s; see seqil/metrics/hf/module.py.
"""

import evaluate

from seqil.metrics.hf.module import SeqilEvaluateMetric


class SeqilRougeLsum(SeqilEvaluateMetric, evaluate.Metric):
    metric_name = "rougeLsum"
