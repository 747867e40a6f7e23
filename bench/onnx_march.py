"""Would the prior run faster as an ONNX graph? Its march step in numpy and in onnxruntime, on the same rays.

    python -m ssnrb bench onnx-march [--out bench/results]   -> bench/results/onnx_march.{json,md}

Issue 26 asks for the prior inside B's ONNX graph, expecting onnxruntime to run it faster than numpy. This
measures the premise on the step that costs the prior most (image_space/analytic_prior._Tracer.march's chunk):
for S march steps of M rays, gather each step's tangent plane (nx, ny, nz, d) from a frame-sized table, take the
ray's height over it and its slope, and test the crossing and the seam between two pixels' planes. Written
twice here, as analytic_prior does it in numpy and as an ONNX graph (onnx.helper, opset 17: Gather and
elementwise nodes, the shapes dynamic in M), both answering the same bool (S - 1, M) to the bit on the same
inputs, timed warm, minimum of repeats, in onnxruntime on 1 and 2 intra-op threads. The rays are synthetic: each
walks 17 steps of 37 pixels across a 1920x1080 table (coherent reads, as a march's are); M is a 256x256
frame's glass pixels (8507) and a 1920x1080 slice (16384).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .stats import machine_facts, write_results

STEPS = 17  # a chunk of AnalyticOptions.chunk = 16 steps and the one before it
TABLE = 1920 * 1080
STRIDE = 37  # pixels between two steps of a ray
RAYS = (8507, 16384)
THREADS = (1, 2)
REPEATS = 20


def march_inputs(rays: int, seed: int = 0) -> dict:
    """The step's inputs: plane tables p0..p3 (TABLE,), ray origins and directions ox..dz (rays,), the steps' t
    (STEPS, rays), increasing, and their pixel index (STEPS, rays); a tenth of the table uncovered (0, 0, 0, -1)."""
    rng = np.random.default_rng(seed)
    planes = [rng.uniform(-1, 1, TABLE).astype(np.float32) for _ in range(4)]
    empty = rng.random(TABLE) < 0.1
    for c, value in enumerate((0.0, 0.0, 0.0, -1.0)):
        planes[c][empty] = value
    start = rng.integers(0, TABLE - STEPS * STRIDE, rays)
    feed = {f"p{c}": planes[c] for c in range(4)}
    feed.update({name: rng.uniform(-1, 1, rays).astype(np.float32) for name in ("ox", "oy", "oz", "dx", "dy", "dz")})
    feed["ts"] = np.sort(rng.random((STEPS, rays)).astype(np.float32), axis=0)
    feed["index"] = (start[None, :] + np.arange(STEPS)[:, None] * STRIDE).astype(np.int64)
    return feed


def numpy_step(feed: dict) -> np.ndarray:
    """analytic_prior's chunk test, as it runs it (a step per row, a ray per column)."""
    nx, ny, nz, d = (np.take(feed[f"p{c}"], feed["index"]) for c in range(4))
    ts = feed["ts"]
    height = feed["ox"] * nx + feed["oy"] * ny + feed["oz"] * nz - d
    slope = feed["dx"] * nx + feed["dy"] * ny + feed["dz"] * nz
    own = height + ts * slope
    before = height[1:] + ts[:-1] * slope[1:]
    after, own_before = own[1:], own[:-1]
    crossed = (before > 0) & (after <= 0)
    covered = (nx[:-1] != 0) | (ny[:-1] != 0) | (nz[:-1] != 0)
    seam = ~crossed & (own_before > 0) & (after <= 0) & covered
    return crossed | seam


def onnx_step_model():
    """numpy_step as an ONNX model (the same arithmetic in the same order)."""
    from onnx import TensorProto, checker, helper

    nodes = []

    def node(op, inputs, output, **attributes):
        nodes.append(helper.make_node(op, inputs, [output], **attributes))
        return output

    def constant(name, value, kind=TensorProto.INT64):
        return node("Constant", [], name, value=helper.make_tensor(name, kind, [] if kind == TensorProto.FLOAT else [1],
                                                                      [value]))

    one, zero, steps, last, axis = (constant(n, v) for n, v in (("one", 1), ("zero", 0), ("steps", STEPS),
                                                                   ("last", STEPS - 1), ("axis", 0)))
    nought = constant("nought", 0.0, TensorProto.FLOAT)

    def rows(x, first, end, output):
        return node("Slice", [x, first, end, axis], output)

    n = [node("Gather", [f"p{c}", "index"], f"g{c}", axis=0) for c in range(4)]
    dot_o = node("Add", [node("Add", [node("Mul", ["ox", n[0]], "h0"), node("Mul", ["oy", n[1]], "h1")], "h01"),
                         node("Mul", ["oz", n[2]], "h2")], "h012")
    height = node("Sub", [dot_o, n[3]], "height")
    slope = node("Add", [node("Add", [node("Mul", ["dx", n[0]], "s0"), node("Mul", ["dy", n[1]], "s1")], "s01"),
                         node("Mul", ["dz", n[2]], "s2")], "slope")
    own = node("Add", [height, node("Mul", ["ts", slope], "ts_slope")], "own")
    before = node("Add", [rows(height, one, steps, "height_next"),
                          node("Mul", [rows("ts", zero, last, "ts_before"), rows(slope, one, steps, "slope_next")],
                               "ts_slope_next")], "before")
    after, own_before = rows(own, one, steps, "after"), rows(own, zero, last, "own_before")
    after_not_above = node("LessOrEqual", [after, nought], "after_not_above")
    crossed = node("And", [node("Greater", [before, nought], "before_above"), after_not_above], "crossed")
    empty = node("And", [node("And", [node("Equal", [rows(n[0], zero, last, "n0"), nought], "z0"),
                                      node("Equal", [rows(n[1], zero, last, "n1"), nought], "z1")], "z01"),
                         node("Equal", [rows(n[2], zero, last, "n2"), nought], "z2")], "z012")
    seam = node("And", [node("And", [node("And", [node("Not", [crossed], "not_crossed"),
                                                  node("Greater", [own_before, nought], "own_above")], "seam0"),
                                     after_not_above], "seam1"), node("Not", [empty], "covered")], "seam")
    node("Or", [crossed, seam], "hit")

    def value(name, kind, shape):
        return helper.make_tensor_value_info(name, kind, shape)

    inputs = [value(f"p{c}", TensorProto.FLOAT, [TABLE]) for c in range(4)]
    inputs += [value(name, TensorProto.FLOAT, ["M"]) for name in ("ox", "oy", "oz", "dx", "dy", "dz")]
    inputs += [value("ts", TensorProto.FLOAT, [STEPS, "M"]), value("index", TensorProto.INT64, [STEPS, "M"])]
    graph = helper.make_graph(nodes, "march_step", inputs, [value("hit", TensorProto.BOOL, [STEPS - 1, "M"])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)  # onnxruntime 1.2x
    checker.check_model(model)
    return model


def _session(model, threads: int):
    import onnxruntime

    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    return onnxruntime.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def _min_ms(call, repeats: int = REPEATS) -> float:
    call()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return round(min(times) * 1e3, 2)


def measure(rays: int, threads=THREADS, repeats: int = REPEATS) -> dict:
    """-> {rays, numpy_ms, onnxruntime_ms {threads: ms}, equal}: both answers checked equal first."""
    feed = march_inputs(rays)
    model = onnx_step_model()
    sessions = {t: _session(model, t) for t in threads}
    expected = numpy_step(feed)
    equal = all(np.array_equal(session.run(None, feed)[0], expected) for session in sessions.values())
    return {"rays": rays, "steps": STEPS, "equal": bool(equal), "numpy_ms": _min_ms(lambda: numpy_step(feed), repeats),
            "onnxruntime_ms": {str(t): _min_ms(lambda s=s: s.run(None, feed), repeats) for t, s in sessions.items()}}


def format_markdown(result: dict) -> str:
    threads = list(result["rows"][0]["onnxruntime_ms"])
    lines = ["# The prior's march step: numpy against onnxruntime", "",
             "Written by `python -m ssnrb bench onnx-march` (bench/onnx_march.py): a chunk of "
             f"{STEPS} march steps' plane gathers and crossing tests (image_space/analytic_prior._Tracer.march) "
             "in numpy and as an ONNX graph, the same answer to the bit; warm, minimum of "
             f"{REPEATS}; load average at the end {result['machine']['load_average']}.", "",
             "| rays | numpy ms (one thread) | " + " | ".join(f"onnxruntime ms, {t} thread(s)" for t in threads)
             + " | equal |", "|---|---|" + "---|" * len(threads) + "---|"]
    for row in result["rows"]:
        lines.append(f"| {row['rays']} | {row['numpy_ms']} | "
                     + " | ".join(str(row["onnxruntime_ms"][t]) for t in threads) + f" | {row['equal']} |")
    return "\n".join(lines) + "\n"


def run(args=None) -> int:
    import onnxruntime

    out = Path(getattr(args, "out", None) or "bench/results")
    rows = []
    for rays in RAYS:
        rows.append(measure(rays))
        print(rows[-1], flush=True)
    result = {"what": __doc__.split("\n\n")[1], "rows": rows,
              "machine": machine_facts(onnxruntime=onnxruntime.__version__, numpy=np.__version__)}
    write_results(out, "onnx_march", result, format_markdown(result))
    print(format_markdown(result))
    return 0
