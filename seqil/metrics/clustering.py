"""How well a clustering of demonstrations recovers their hidden experts: purity and the
adjusted Rand index (Hubert & Arabie 1985, scikit-learn's implementation)."""

from __future__ import annotations

from collections.abc import Sequence

from seqil.errors import SeqilError


def cluster_agreement(assignments: Sequence[int], origins: Sequence[str]) -> dict[str, float]:
    """Purity (each cluster counted as its majority origin) and the adjusted Rand index
    (scikit-learn's) of hard assignments against the hidden origins."""
    from sklearn.metrics import adjusted_rand_score
    from sklearn.metrics.cluster import contingency_matrix

    if len(assignments) != len(origins):
        raise SeqilError(f"{len(assignments)} assignments but {len(origins)} origins")
    table = contingency_matrix(list(origins), list(assignments))
    return {
        "purity": float(table.max(axis=0).sum() / max(len(origins), 1)),
        "adjusted_rand": float(adjusted_rand_score(list(origins), list(assignments))),
    }


def cluster_origins(assignments: Sequence[int], origins: Sequence[str], k: int) -> list[str]:
    """Each cluster's majority origin (``""`` for a cluster with no demonstration)."""
    out = []
    for j in range(k):
        mine = [o for a, o in zip(assignments, origins, strict=True) if a == j]
        out.append(max(sorted(set(mine)), key=mine.count) if mine else "")
    return out
