"""seqil's ``bleu`` metric as an ``evaluate`` module: ``evaluate.load(<this folder>)``.

Its scores are ``get_metric("bleu").compute``'s; see seqil/metrics/hf/module.py.
"""

import evaluate

from seqil.metrics.hf.module import SeqilEvaluateMetric


class SeqilBleu(SeqilEvaluateMetric, evaluate.Metric):
    metric_name = "bleu"
