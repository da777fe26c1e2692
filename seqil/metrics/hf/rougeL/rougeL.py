"""seqil's ``rougeL`` metric as an ``evaluate`` module: ``evaluate.load(<this folder>)``.

Its scores are ``get_metric("rougeL").compute``'s; see seqil/metrics/hf/module.py.
"""

import evaluate

from seqil.metrics.hf.module import SeqilEvaluateMetric


class SeqilRougeL(SeqilEvaluateMetric, evaluate.Metric):
    metric_name = "rougeL"
