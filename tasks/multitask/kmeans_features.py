"""Which source features let k-means start em_mixture: purity and adjusted Rand index of
k-means (K = 2, em_mixture's own code) against the hidden origin of each pool's training
demonstrations, for each feature set. Run once to choose em_mixture's ``kmeans_features``
default; the choice reads the hidden origin of the TRAINING pool (never a test split), so
the training purity of a k-means start is optimistic for the chosen features.

    python tasks/multitask/kmeans_features.py
"""

from __future__ import annotations

import sys


def main() -> int:
    from datasets.utils.logging import disable_progress_bar

    from seqil.algorithms.multitask.em_mixture import KMEANS_FEATURES, kmeans_responsibilities
    from seqil.metrics.clustering import cluster_agreement
    from seqil.tasks import get_task

    disable_progress_bar()
    print("| pool | features | purity | adjusted Rand | share in cluster 1 |")
    print("|---|---|---|---|---|")
    for pool in ("pool_ner", "pool_descramble"):
        task = get_task("pooled", family=f"tasks/multitask/families/{pool}.yaml")
        train = task.load(split="train")
        for features in KMEANS_FEATURES:
            z = kmeans_responsibilities(list(train["source"]), 2, 100, 0, features)
            labels = z.argmax(1).tolist()
            scores = cluster_agreement(labels, list(train["origin"]))
            print(f"| {pool} | {features} | {scores['purity']:.3f} | "
                  f"{scores['adjusted_rand']:.3f} | {sum(labels) / len(labels):.2f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
