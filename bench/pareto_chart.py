"""The speed-accuracy chart of ``bench pareto`` (bench/results/pareto.png).

Three panels, x = ms per frame on a log axis: T.L1 and FLIP of the final image against
the 1024-spp Cycles reference (every point: networks, references, Cycles spp ladder,
EEVEE), and R.L1 against B's own ms (the R-buffer generators only). Each point is
labelled; the Pareto front (lower-left is better) is drawn as a step line.
"""

from __future__ import annotations

from pathlib import Path

STYLE = {"network": ("o", "tab:blue"), "reference": ("X", "tab:gray"), "render": ("s", "tab:red")}
METHOD_COLOURS = {"ssnrb": "tab:blue", "screen": "tab:orange", "uv": "tab:green", "glassnet": "tab:purple",
                  "identity": "tab:gray", "oracle": "black", "cycles": "tab:red", "eevee": "tab:brown"}


def _panel(axis, points: list[dict], x_key, y_key, front: list[str] | None, title: str, xlabel: str):
    shown = [p for p in points if p.get(x_key) is not None and p.get(y_key) is not None]
    for p in shown:
        marker, _ = STYLE.get(p.get("kind"), ("o", "tab:blue"))
        if p.get("architecture") == "crystalnet":
            marker = "D"
        colour = METHOD_COLOURS.get(p.get("method"), "tab:blue")
        axis.scatter(p[x_key], p[y_key], marker=marker, color=colour, s=28, zorder=3,
                     edgecolors="k" if front and p["name"] in front else "none", linewidths=0.8)
        axis.annotate(p["name"], (p[x_key], p[y_key]), fontsize=6, xytext=(3, 2), textcoords="offset points")
    cycles = sorted((p for p in shown if p.get("method") == "cycles"), key=lambda p: p[x_key])
    if len(cycles) > 1:
        axis.plot([p[x_key] for p in cycles], [p[y_key] for p in cycles], color="tab:red", lw=0.6, alpha=0.5)
    if front:
        by_name = {p["name"]: p for p in shown}
        line = [by_name[n] for n in front if n in by_name]
        axis.plot([p[x_key] for p in line], [p[y_key] for p in line], drawstyle="steps-post", color="k", lw=1.0,
                  alpha=0.7, label="Pareto front", zorder=2)
        axis.legend(fontsize=7, loc="upper right")
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    axis.set_xscale("log")
    # plain numbers at 1-2-5 steps: a panel spanning under a decade still gets readable ticks
    axis.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    axis.xaxis.set_major_formatter(ScalarFormatter())
    axis.xaxis.set_minor_formatter(NullFormatter())
    axis.set_xlabel(xlabel, fontsize=8)
    axis.set_ylabel(title, fontsize=8)
    axis.grid(True, which="both", alpha=0.25)
    axis.tick_params(labelsize=7)


def draw(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = result["points"]
    timing = result["front_timing"]
    figure, axes = plt.subplots(1, 3, figsize=(16, 5.2))
    xlabel = f"ms per frame (networks: B + lookup + R, {timing}; renders: wall time)"
    _panel(axes[0], points, "total_ms", "t_l1", result["fronts"]["t_l1"], "T.L1 vs 1024-spp Cycles (lower better)",
           xlabel)
    _panel(axes[1], points, "total_ms", "flip", result["fronts"]["flip"], "FLIP vs 1024-spp Cycles (lower better)",
           xlabel)
    generators = [{**p, "ms_b": p["ms"][timing]["b"]} for p in points
                  if p.get("kind") == "network" and p.get("ms", {}).get(timing, {}).get("b") is not None]
    _panel(axes[2], generators, "ms_b", "r_l1", None, "R.L1 (lower better)", f"B ms per frame ({timing})")
    gbuffer = result.get("gbuffer_ms_per_frame")
    figure.suptitle("SSNRB speed vs accuracy, bunny draft (64²)" + (
        f"; networks also need the G-buffer render: {gbuffer:.0f} ms (EEVEE, software GL here)" if gbuffer else ""),
        fontsize=9)
    figure.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.png")
    figure.savefig(tmp, dpi=110)
    plt.close(figure)
    tmp.replace(path)
