"""datasize.png: graph accuracy and F1 (training threshold and best-F1) against the number of
transitions, CDL and Reg, from the result.json files beside this script (60,000: the seed-0 runs
of ../manipulation-60k/models; crosses: CDL's seeds 1 and 2 at 540,000, a diamond: the mean of
the three seeds there).

    python docs/results/manipulation-datasize/plot.py
"""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
from matplotlib import pyplot as plt

HERE = Path(__file__).parent
PAPER = {"accuracy": 0.902, "f1": 0.754}


def runs(method: str) -> list[tuple[int, dict]]:
    found = [
        (int(p.parent.parent.name), p)
        for p in HERE.glob(f"*/{method}/result.json")
        if p.parent.parent.name.isdigit()
    ]
    found.append((60_000, HERE.parent / "manipulation-60k" / "models" / method / "result.json"))
    return [(n, json.loads(p.read_text())["metrics"]) for n, p in sorted(found)]


def main() -> None:
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), constrained_layout=True)
    for ax, (key, best, title) in zip(
        axes, [("accuracy", "best_accuracy", "accuracy"), ("f1", "best_f1", "F1")], strict=True
    ):
        for method, color in (("cdl", "tab:blue"), ("reg", "tab:orange")):
            rows = runs(method)
            n = [r[0] for r in rows]
            label = method.upper() if method == "cdl" else "Reg"
            ax.plot(n, [r[1][key] for r in rows], "o-", color=color, label=f"{label}, 0.002")
            ax.plot(n, [r[1][best] for r in rows], "s--", color=color, label=f"{label}, best-F1")
        seeds = [HERE / "540000" / "cdl" / "result.json"]
        seeds += [HERE / f"540000-seed{k}" / "cdl" / "result.json" for k in (1, 2)]
        values = [json.loads(p.read_text())["metrics"][best] for p in seeds if p.exists()]
        ax.plot([540_000] * (len(values) - 1), values[1:], "x", color="tab:blue", ms=8,
                label="CDL seeds 1, 2, best-F1")  # fmt: skip
        ax.plot([540_000], [sum(values) / len(values)], "D", color="navy", ms=6,
                label=f"CDL mean of {len(values)} seeds, best-F1")  # fmt: skip
        ax.axhline(PAPER[key], color="gray", ls=":", label="paper CDL (1.8M)")
        ax.set_xscale("log")
        sizes = [r[0] for r in runs("cdl")]
        ax.set_xticks(sizes, [f"{n // 1000}K" for n in sizes])
        ax.minorticks_off()
        ax.set_xlabel("transitions (5,000 updates, batch 128)")
        ax.set_title(f"graph {title}")
    axes[0].legend(fontsize=7)
    fig.savefig(HERE / "datasize.png", dpi=120)


if __name__ == "__main__":
    main()
