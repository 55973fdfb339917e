"""The README's embedding example runs as written (its asserts check the results)."""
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
