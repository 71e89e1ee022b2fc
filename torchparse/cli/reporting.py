"""The report of a model's metrics (:mod:`torchparse.learning.report`): a table on stdout, one
column per iteration, as the paper's Table 1."""

from __future__ import annotations

from ..learning.report import evaluation_batch, metrics_json, metrics_of, report

__all__ = ["evaluation_batch", "metrics_json", "metrics_of", "print_report", "report"]


def print_report(metrics: list[dict], title: str) -> None:
    """One column per iteration (Iter 0 = edge model), as the paper's Table 1.

    Examples:
        >>> from torchparse.cli import print_report
        >>> score = {"mean_neg_log_prob": 3.5, "num_scored": 2, "num_unsupported": 0}
        >>> iteration = {"score": score, "num_latent_poses": 0, "pcp": {"overall": 50.0}, "pck": {"overall": 75.0}}
        >>> print_report([iteration, iteration], "demo")  # doctest: +NORMALIZE_WHITESPACE, +ELLIPSIS
        <BLANKLINE>
        == demo ==
        paper's score (mean -log P(L_gt | I)) over 2 images; 0 ground-truth poses outside ... counted apart
                                 Iter 0   Iter 1
          -log P(L_gt | I)         3.50     3.50
          unsupported                 0        0
        strict PCP %
          overall                  50.0     50.0
        PCK@0.1 %
          overall                  75.0     75.0
    """
    columns = [f"Iter {i}" for i in range(len(metrics))]
    first = metrics[0]["score"]
    print(f"\n== {title} ==")
    print(
        f"paper's score (mean -log P(L_gt | I)) over {first['num_scored']} images; {first['num_unsupported']} "
        "ground-truth poses outside the model's support are counted apart"
        + (
            f"; {metrics[0]['num_latent_poses']} poses with unlabelled parts marginalise them"
            if metrics[0]["num_latent_poses"]
            else ""
        )
    )
    header = f"{'':<22}" + "".join(f"{c:>9}" for c in columns)
    print(header)
    print(f"{'  -log P(L_gt | I)':<22}" + "".join(f"{m['score']['mean_neg_log_prob']:>9.2f}" for m in metrics))
    print(f"{'  unsupported':<22}" + "".join(f"{m['score']['num_unsupported']:>9d}" for m in metrics))
    sections = [
        ("strict PCP %", "pcp"),
        ("PCK@0.1 %", "pck"),
        ("double counted % (left and right within 0.2 x)", "double_counting"),
    ]
    for section, key in sections:
        if key not in metrics[0]:
            continue
        print(section)
        for name in metrics[0][key]:
            print(f"  {name:<20}" + "".join(f"{m[key][name]:>9.1f}" for m in metrics))
