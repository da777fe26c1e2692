"""seqil: sequence generation as imitation learning.

Importing the package registers the gymnasium environments (``seqil/NER-v0``,
``seqil/Descramble-v0``, ``seqil/Summarize-v0``); heavy modules (torch, transformers) are
imported only when something that needs them is used.
"""

from __future__ import annotations

from seqil.errors import DataFormatError, SeqilError, UnknownNameError
from seqil.mdp.registration import register_environments

register_environments()

__version__ = "0.1.0"

__all__ = ["DataFormatError", "SeqilError", "UnknownNameError", "__version__"]
