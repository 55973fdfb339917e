"""The README's examples run as written, and do what the text says."""
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_embedding_example():
    text = README.read_text()
    section = text.split("## Embedding the planner in JAX code", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    assert namespace["totals"].shape == (3, 200, 200)
    # The three sweep members differ: sigma_theta reaches the directional layer.
    totals = namespace["totals"]
    assert float(abs(totals[0] - totals[2]).max()) > 1e-3


def test_readme_world_example():
    section = README.read_text().split("## The world", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    frames, state, m = namespace["frames"], namespace["state"], namespace["m"]
    assert frames.depth.shape == (4, 120, 160) and float(frames.depth.max()) > 0
    assert [int(a) for a in state.num_steps] == [1, 1, 1, 1]
    assert bool(state.called_stop[3]) and not bool(state.called_stop[0])
    assert float(m.success.sum()) == 0.0  # nobody stopped at a goal after one step
