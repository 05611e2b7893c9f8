"""Print the cost gap of the k-feature controllers of Section 4B and plot it against k.

    .venv/bin/python benchmarks/bench_features.py [--n 20] [--out logs/features_gap.png]

Cohesive cost (built-in ``cohesive`` with its graph replaced by a ring, a path and a complete
graph on n agents) and soft structural constraints (built-in ``structural``): the controller keeps
the k dominant features (largest Laplacian eigenvalues, largest singular values); its cost is
evaluated on the true team cost (full Laplacian, full H and S) and compared with the exact
centralized optimum. The gap must vanish (<= 1e-9) at full rank.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from deepteams.common.model.features import cost_gap  # noqa: E402
from deepteams.common.model.scenario import load  # noqa: E402
from deepteams.common.model.structural import terms_for_gap  # noqa: E402

FLOOR = 1e-16  # gaps at round-off are drawn here on the log axis


def sweeps(n: int) -> dict[str, tuple[float, list[tuple[int, float, float]]]]:
    out = {}
    base = load("cohesive")
    weight = base.tables.features.cohesive.weight
    for graph in ("ring", "path", "complete"):
        cohesive = {"graph": graph, "weight": weight}
        sc = load("cohesive", overrides={"team.n": n, "features.cohesive": cohesive})
        out[f"cohesive, {graph}, n={n}"] = cost_gap(sc, list(range(n + 1)))
    sc = load("structural", overrides={"team.n": n})
    out[f"structural (actions + dynamics), ring, n={n}"] = cost_gap(sc, list(range(n + 1)), terms_for_gap)
    return out


def table(results: dict[str, tuple[float, list[tuple[int, float, float]]]]) -> str:
    lines = []
    for name, (opt, rows) in results.items():
        lines.append(f"{name}: exact centralized optimum J* = {opt:.10g}")
        lines.append(f"{'k':>4} {'J(k) on the true cost':>22} {'(J(k) - J*) / J*':>18}")
        lines += [f"{k:>4} {c:>22.10g} {g:>18.3e}" for k, c, g in rows]
        lines.append("")
    return "\n".join(lines)


def plot(results: dict[str, tuple[float, list[tuple[int, float, float]]]], out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for (name, (_, rows)), marker in zip(results.items(), "osd^", strict=False):
        ks = [k for k, _, _ in rows]
        gaps = [max(g, FLOOR) for _, _, g in rows]
        ax.semilogy(ks, gaps, marker=marker, ms=4, label=name)
    ax.axhline(1e-9, color="grey", ls=":", lw=1, label="1e-9 (exactness tolerance)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("k = number of dominant features kept")
    ax.set_ylabel("relative cost gap (J(k) - J*) / J*")
    ax.set_title("Truncated feature controllers vs the exact centralized optimum")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=20, help="number of agents (default 20)")
    ap.add_argument("--out", type=Path, default=Path("logs/features_gap.png"), help="PNG to write")
    args = ap.parse_args()
    results = sweeps(args.n)
    print(table(results))
    for name, (_, rows) in results.items():
        assert abs(rows[-1][2]) <= 1e-9, f"{name}: the full-rank controller is not optimal"
    print(plot(results, args.out))


if __name__ == "__main__":
    main()
