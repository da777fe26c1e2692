"""seqil's ``gleu`` metric as an ``evaluate`` module: ``evaluate.load(<this folder>)``.

Its scores are ``get_metric("gleu").compute``'s; see seqil/metrics/hf/module.py.
"""

import evaluate

from seqil.metrics.hf.module import SeqilEvaluateMetric


class SeqilGleu(SeqilEvaluateMetric, evaluate.Metric):
    metric_name = "gleu"
