"""seqil's ``span_f1`` metric as an ``evaluate`` module: ``evaluate.load(<this folder>)``.

Its scores are ``get_metric("span_f1").compute``'s; see seqil/metrics/hf/module.py.
"""

import evaluate

from seqil.metrics.hf.module import SeqilEvaluateMetric


class SeqilSpanF1(SeqilEvaluateMetric, evaluate.Metric):
    metric_name = "span_f1"
