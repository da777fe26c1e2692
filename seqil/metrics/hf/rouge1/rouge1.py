"""seqil's ``rouge1`` metric as an ``evaluate`` module: ``evaluate.load(<this folder>)``.

Its scores are ``get_metric("rouge1").compute``'s; see seqil/metrics/hf/module.py.
"""

import evaluate

from seqil.metrics.hf.module import SeqilEvaluateMetric


class SeqilRouge1(SeqilEvaluateMetric, evaluate.Metric):
    metric_name = "rouge1"
