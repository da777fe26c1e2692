"""seqil's ``token_accuracy`` metric as an ``evaluate`` module: ``evaluate.load(<this folder>)``.

Its scores are ``get_metric("token_accuracy").compute``'s; see seqil/metrics/hf/module.py.
"""

import evaluate

from seqil.metrics.hf.module import SeqilEvaluateMetric


class SeqilTokenAccuracy(SeqilEvaluateMetric, evaluate.Metric):
    metric_name = "token_accuracy"
