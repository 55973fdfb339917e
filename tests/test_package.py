"""Package hygiene: the planner never imports torch, and its public names resolve."""
import subprocess
import sys

import mvpnav_jax


def test_mvpnav_jax_does_not_import_torch():
    code = "import sys, mvpnav_jax; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_public_names_resolve():
    for name in mvpnav_jax.__all__:
        assert getattr(mvpnav_jax, name) is not None, name


def _imports(path):
    """The project modules a file imports (absolute names; relative ones resolved)."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    package = ".".join(path.relative_to(root).with_suffix("").parts[:-1])
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            found |= {f"{base}.{a.name}" for a in node.names} | {base}
    return {n for n in found if n.split(".")[0] in ("mvpnav_jax", "perception", "eval")}


def test_imports_point_down_the_layers():
    """``eval/__init__``'s rule: world < agent < run < tune < bench; perception reads only the
    category names of the world; mvpnav_jax imports nothing of the project."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    forbidden = {"mvpnav_jax": ("perception", "eval"),
                 "eval.world": ("eval.agent", "eval.run", "eval.tune", "eval.bench"),
                 "eval.agent": ("eval.run", "eval.tune", "eval.bench"),
                 "eval.run": ("eval.tune", "eval.bench"), "eval.tune": ("eval.bench",)}
    # the command line starts the tuning and the benchmarks
    allowed = {"eval/run/cli.py": ("eval.tune", "eval.bench")}

    def under(name, prefixes):
        return any((name + ".").startswith(p + ".") for p in prefixes)

    bad = []
    for layer, banned in [*forbidden.items(), ("perception", ("eval",))]:
        for path in sorted((root / layer.replace(".", "/")).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            for name in _imports(path):
                if layer == "perception" and under(name, ("eval.world.scenes.vocabulary",)):
                    continue
                if under(name, banned) and not under(name, allowed.get(rel, ())):
                    bad.append(f"{rel} imports {name}")
    assert not bad, "\n".join(bad)
    # the scan sees what it should: the allowed exceptions are there
    assert "eval.world.scenes.vocabulary" in _imports(root / "perception" / "gssl.py")
    assert any(n.startswith("eval.bench") for n in _imports(root / "eval" / "run" / "cli.py"))
