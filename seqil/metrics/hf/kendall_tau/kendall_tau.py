"""seqil's ``kendall_tau`` metric as an ``evaluate`` module: ``evaluate.load(<this folder>)``.

Its scores are ``get_metric("kendall_tau").compute``'s; see seqil/metrics/hf/module.py.
"""

import evaluate

from seqil.metrics.hf.module import SeqilEvaluateMetric


class SeqilKendallTau(SeqilEvaluateMetric, evaluate.Metric):
    metric_name = "kendall_tau"
