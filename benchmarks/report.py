"""Print the markdown tables of docs/benchmarks.md from the files in benchmarks/results/.

python benchmarks/report.py            # after env_throughput.py, the baseline evaluations, ...
"""

from __future__ import annotations

import csv
import json
import statistics
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
SCALES = ["40x40/8", "80x80/32", "160x160/128", "240x240/288", "320x320/512", "400x400/800"]


def throughput() -> str:
    data = json.loads((RESULTS / "env_throughput.json").read_text())
    lines = [
        f"Measured {data['date']} at commit {(data['source']['git']['commit'] or 'unknown')[:7]} on "
        f"{data['machine']['cpu']} ({data['machine']['nproc']} cores), "
        f"numpy {data['machine']['numpy']}; medians of {data['results'][0]['repeats']} fresh processes, "
        f"{data['results'][0]['steps']} random-action steps after 10 warm-up steps.",
        "",
        _row("map / agents", "API", "reset s", "agent-steps/s", "peak RSS MB", "x POGEMA", "x POGEMA PZ"),
        _row(*["---"] * 7),
    ]
    for r in data["results"]:
        ours = r["system"].startswith("mapf")
        name = r["api"] if ours else f"POGEMA {r['api']}"
        ratios = (f"{r['x_pogema_native']:.2f}", f"{r['x_pogema_pettingzoo']:.2f}") if ours else ("—", "—")
        scale = f"{r['map_size']} / {r['num_agents']}"
        speed = f"{r['agent_steps_per_s']:,.0f}"
        lines.append(_row(scale, name, f"{r['reset_s']:.3f}", speed, f"{r['peak_rss_mb']:.0f}", *ratios))
    return "\n".join(lines)


def baselines(policies=("greedy", "congestion")) -> str:
    rows: dict[tuple[str, str], list[dict[str, str]]] = {}
    for policy in policies:
        path = RESULTS / f"baseline_{policy}" / "results.csv"
        if path.exists():
            for r in csv.DictReader(open(path)):
                rows.setdefault((r["scale"], policy), []).append(r)
    paper_csv = Path(__file__).resolve().parents[1] / "src" / "mapf_regions_env" / "data" / "paper_table2.csv"
    paper = list(csv.DictReader(line for line in open(paper_csv) if not line.startswith("#")))
    head = ("scale", "model", "cases", "SR", "AS", "MS", "CA", "CO", "AS/LB", "MS/LB", "moves", "wall s")
    lines = [_row(*head), _row(*["---"] * len(head))]
    for scale in SCALES:
        side, agents = scale.split("x")[0], scale.split("/")[1]
        for policy in policies:
            group = rows.get((scale, policy))
            if not group:
                continue

            def mean(key: str, g=group) -> float:
                return statistics.mean(float(x[key]) for x in g if key in x)

            moves = f"{mean('average_moves'):.1f}" if "average_moves" in group[0] else ""
            values = [f"{mean(k):.2f}" for k in ("success",)]
            values += [f"{mean(k):.1f}" for k in ("average_steps", "makespan", "collisions_agents")]
            values += [f"{mean(k):.2f}" for k in ("collisions_obstacles", "average_steps_ratio")]
            values += [f"{mean('makespan_ratio'):.2f}"]
            lines.append(_row(scale, f"{policy} (ours)", len(group), *values, moves, f"{mean('wall_s'):.1f}"))
        for p in paper:
            if p["map_size"] == side and p["n_agents"] == agents:
                paper_values = [p[k] for k in ("SR", "AS", "MS", "CA", "CO")]
                lines.append(_row(scale, f"{p['model']} (paper)", 100, *paper_values, "", "", "", ""))
    return "\n".join(lines)


def _row(*cells: object) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


if __name__ == "__main__":
    print(throughput())
    print()
    print(baselines())
