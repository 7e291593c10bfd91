"""results.json -> table.md (one row per policy, execution mode and delay) and chunking.png."""

from __future__ import annotations

import json
from pathlib import Path

COLUMNS = ("policy", "execution", "D", "episodes", "success", "max switch step (rad)", "mean switch step (rad)",
           "mean jerk (rad/s³)", "IDM ms (median)", "calls")


def markdown(doc: dict) -> str:
    lines = [f"Chunk switching under inference delay: {doc['model']}; pick tasks {', '.join(doc['tasks'])}, "
             f"seeds {doc['seeds']}.", "",
             "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for c in doc["cells"]:
        idm = "-" if c["idm_ms"] is None else f"{c['idm_ms']:.1f}"
        lines.append(f"| {c['policy']} | {c['execution']} | {c['delay']} | {c['episodes']} | {c['success']:.0%} | "
                     f"{c['max_switch_step']:.3f} | {c['mean_switch_step']:.3f} | {c['mean_jerk']:.1f} | {idm} | "
                     f"{c['calls']} |")
    for jac, ratio in doc.get("idm_ratios", {}).items():
        lines += ["", f"IDM stage time, rtc-{jac} / plain (the other modes), medians: {ratio:.2f}x."]
    lines += ["", "Switch steps and jerk are read from the commanded arm-joint targets (before the sim's 0.2 rad/step "
              "rate limit); the first chunk of an episode is not a switch. Sync holds still for D steps per call; "
              "the other modes keep executing the old chunk for D steps, then switch (blend: fade over 8 steps, so "
              "its switch step is a ninth of the gap and the rest shows in the jerk; rtc: the server continued "
              "the chunk)."]
    return "\n".join(lines) + "\n"


def plot(doc: dict, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 3.8))
    FigureCanvasAgg(fig)
    panels = (("max_switch_step", "largest arm-joint step at a switch (rad)"),
              ("mean_jerk", "mean jerk (rad/s³)"), ("success", "success rate"))
    axes = fig.subplots(1, len(panels))
    for ax, (key, title) in zip(axes, panels, strict=True):
        for c_policy, style in (("model", "-o"), ("expert", "--x")):
            for execution in dict.fromkeys(c["execution"] for c in doc["cells"]):  # rtc-identity, rtc-vjp, ...
                cells = [c for c in doc["cells"] if c["policy"] == c_policy and c["execution"] == execution]
                if cells:
                    ax.plot([c["delay"] for c in cells], [c[key] for c in cells], style,
                            label=f"{c_policy} {execution}")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("inference delay D (control steps)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def write(doc: dict, out: str | Path) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(doc, indent=1))
    (out / "table.md").write_text(markdown(doc))
    return [out / "results.json", out / "table.md", plot(doc, out / "chunking.png")]
