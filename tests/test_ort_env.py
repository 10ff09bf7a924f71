"""The process-wide onnxruntime pool: every session attaches to it, per-session pools are refused."""
from __future__ import annotations

import subprocess
import sys
import textwrap


def _run(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout


_GRAPH = """
    import warnings
    import numpy as np
    import onnxruntime as ort
    from onnx import TensorProto, helper
    from mempose.runtime import ort_env
    node = helper.make_node("Relu", ["x"], ["y"])
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2])])
    blob = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()
    feed = {"x": np.array([-1.0, 2.0], np.float32)}
"""


def test_library_sessions_leave_onnxruntime_global_state_alone():
    # A robot process opens its own sessions before and after mempose's (the default: no global pool).
    out = _run(_GRAPH + """
    before = ort.InferenceSession(blob, providers=["CPUExecutionProvider"])
    ours = ort_env.open_session(blob, threads=1)
    assert ort_env.global_pool_threads() is None
    after = ort.InferenceSession(blob, providers=["CPUExecutionProvider"])
    print(before.run(None, feed)[0].tolist(), ours.run(None, feed)[0].tolist(), after.run(None, feed)[0].tolist())
    """)
    assert out.strip() == "[0.0, 2.0] [0.0, 2.0] [0.0, 2.0]"


def test_configure_global_pool_fixes_the_size_and_later_sizes_warn():
    out = _run(_GRAPH + """
    assert ort_env.configure_global_pool(1) == 1
    first = ort_env.open_session(blob)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        second = ort_env.open_session(blob, threads=2)
    assert any("has 1 threads" in str(w.message) for w in caught), [str(w.message) for w in caught]
    assert ort_env.global_pool_threads() == 1
    print(first.run(None, feed)[0].tolist(), second.run(None, feed)[0].tolist())
    """)
    assert out.strip() == "[0.0, 2.0] [0.0, 2.0]"


def test_a_direct_per_session_pool_is_refused_once_the_global_pool_exists():
    # The onnxruntime rule that makes the global pool opt-in (mempose-run and fps.py own their process).
    out = _run(_GRAPH + """
    ort_env.configure_global_pool(1)
    ort_env.open_session(blob)
    try:
        ort.InferenceSession(blob, providers=["CPUExecutionProvider"])
    except Exception as exc:
        print("refused:", "use_per_session_threads must be false" in str(exc))
    """)
    assert out.strip().splitlines()[-1] == "refused: True"


def test_a_global_pool_made_by_someone_else_is_joined():
    out = _run(_GRAPH + """
    ort.set_global_thread_pool_sizes(1, 1)  # the host program's choice, not mempose's
    session = ort_env.open_session(blob, threads=1)  # onnxruntime prints its refusal once, then we join
    again = ort_env.open_session(blob, threads=1)
    print(session.run(None, feed)[0].tolist(), again.run(None, feed)[0].tolist())
    """)
    assert out.strip().splitlines()[-1] == "[0.0, 2.0] [0.0, 2.0]"


def test_threads_below_one_are_refused():
    out = _run(_GRAPH + """
    for bad in (0, -3):
        try:
            ort_env.open_session(blob, threads=bad)
        except ValueError as exc:
            print("refused", bad, "at least 1" in str(exc))
    """)
    assert out.strip().splitlines() == ["refused 0 True", "refused -3 True"]
