"""seqil's ``rouge2`` metric as an ``evaluate`` module: ``evaluate.load(<this folder>)``.

Its scores are ``get_metric("rouge2").compute``'s; see seqil/metrics/hf/module.py.
"""

import evaluate

from seqil.metrics.hf.module import SeqilEvaluateMetric


class SeqilRouge2(SeqilEvaluateMetric, evaluate.Metric):
    metric_name = "rouge2"
