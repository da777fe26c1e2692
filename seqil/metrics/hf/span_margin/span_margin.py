"""seqil's ``span_margin`` metric as an ``evaluate`` module: ``evaluate.load(<this folder>)``.

Its scores are ``get_metric("span_margin").compute``'s; see seqil/metrics/hf/module.py.
"""

import evaluate

from seqil.metrics.hf.module import SeqilEvaluateMetric


class SeqilSpanMargin(SeqilEvaluateMetric, evaluate.Metric):
    metric_name = "span_margin"
