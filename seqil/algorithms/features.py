"""The one state(-action) representation of the reward-learning and lazy learners.

GAIL's and AIRL's discriminators, RED's random and predictor networks, DRIL's cost and the
lazy learners' nearest-neighbour store all see a state s_t = (x, ŷ_<t) the same way:

    φ(s_t)    = the last decoder hidden state of a FROZEN copy of a policy after the decoder
                input [start] + ŷ_<t (the source enters through its encoder),
    φ(s_t, a) = [φ(s_t); E_out[a]]  with E_out[a] that copy's output-embedding row of a.

φ(s_t) is ``seqil.models.features.decoder_states`` — the same numbers the lazy learners
(knn, lwl) store and query. The frozen copy is the run's starting policy — ``--model``
(e.g. a BC run folder, the talk's setting) or the freshly built tiny T5 — taken once,
before any update, and never trained. It carries no information about the example's
reference beyond what a pair itself shows: an expert pair is the reference prefix and its
next token, a policy pair the policy's own prefix and action, and φ reads nothing else
(docs/design.md §4.11). (The lazy learners freeze a BC-trained policy instead: their
features must already separate the expert's states.)
"""

from __future__ import annotations

# The class lives in the models layer, beside ``decoder_states``: ``seqil evaluate`` reads it
# too (a lifelong run's sampled form, ``seqil.mdp.lifelong``), and evaluation may not import
# the learners.
from seqil.models.features import StateFeatures

__all__ = ["StateFeatures"]
