"""bench onnx-march compares like with like: its ONNX graph of the prior's march step gives numpy's answer, bit for
bit, and the same graph with one node broken does not."""

import numpy as np

from ssnrb.bench import onnx_march


def test_the_onnx_march_step_answers_as_numpy_does():
    row = onnx_march.measure(700, threads=(1,), repeats=1)
    assert row["equal"] and row["numpy_ms"] > 0 and row["onnxruntime_ms"]["1"] > 0
    feed = onnx_march.march_inputs(700)
    hits = onnx_march.numpy_step(feed)
    assert 0 < hits.mean() < 0.9  # the inputs cross planes, and not everywhere
    broken = onnx_march.onnx_step_model()
    next(n for n in broken.graph.node if n.output[0] == "height").op_type = "Add"  # n . o + d, not n . o - d
    assert not np.array_equal(onnx_march._session(broken, 1).run(None, feed)[0], hits)
