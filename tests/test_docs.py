"""The README and the docs pages: their examples run as written and do what the text says, their
links and images point to files that exist, and the ``mvpnav`` commands they show parse.

Every ```python block of README.md and docs/*.md runs, each in a fresh namespace, except on the
pages in SEQUENTIAL, whose blocks run in order in one namespace. A block whose first line is
``# not run: <reason>`` is skipped.
"""
import argparse
import ast
import functools
import re
import shlex
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = REPO / "docs"
PAGES = [README] + sorted(DOCS.glob("*.md"))
CHANGELOG = REPO / "CHANGELOG.md"
# README.md: the sweep block builds the toy map that the embedding block then plans on.
SEQUENTIAL = {"README.md"}
NOT_RUN = "# not run:"
BENCHMARKS = ("kernels", "sim", "perception", "eval", "scale", "scale-long", "sweep", "chat",
              "ray", "tune")

FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```[ \t]*$", re.S | re.M)


def _name(page: Path) -> str:
    return page.relative_to(REPO).as_posix()


def _blocks(page: Path, lang: tuple[str, ...]):
    """(first line number of the code, code) of each fenced block in one of ``lang``."""
    text = page.read_text()
    for m in FENCE.finditer(text):
        if m.group(1) in lang:
            yield text.count("\n", 0, m.start(2)) + 1, m.group(2)


@functools.lru_cache(maxsize=None)
def run_page(name: str) -> tuple[dict | None, ...]:
    """Run the page's python blocks; one namespace per block (the same dict for every block of a
    SEQUENTIAL page), None for a skipped block."""
    page = REPO / name
    shared: dict = {"__name__": "__docs__"}
    out = []
    for line, code in _blocks(page, ("python",)):
        if code.lstrip().startswith(NOT_RUN):
            out.append(None)
            continue
        namespace = shared if name in SEQUENTIAL else {"__name__": "__docs__"}
        # blank lines first, so a traceback names the page's own line numbers
        exec(compile("\n" * (line - 1) + code, str(page), "exec"), namespace)
        out.append(namespace)
    return tuple(out)


def _namespace_with(name: str, variable: str) -> dict:
    found = [ns for ns in run_page(name) if ns is not None and variable in ns]
    assert found, f"no python block of {name} defines {variable!r}"
    return found[-1]


@pytest.fixture
def in_repo(monkeypatch):
    monkeypatch.chdir(REPO)


@pytest.mark.parametrize("name", [_name(p) for p in PAGES])
def test_every_python_block_runs(name, in_repo):
    blocks = list(_blocks(REPO / name, ("python",)))
    run_page(name)
    skipped = [line for line, code in blocks if code.lstrip().startswith(NOT_RUN)]
    assert len(skipped) <= 1, f"{name}: more than one block not run (lines {skipped})"
    for line, code in blocks:
        first = code.lstrip().splitlines()[0] if code.strip() else ""
        if first.startswith(NOT_RUN):
            assert first[len(NOT_RUN):].strip(), f"{name}:{line}: '# not run:' gives no reason"


def test_readme_sweep_example(in_repo):
    totals = _namespace_with("README.md", "totals")["totals"]
    assert totals.shape == (3, 200, 200)
    # The three sweep members differ: sigma_theta reaches the directional layer.
    assert float(abs(totals[0] - totals[2]).max()) > 1e-3


def test_readme_embedding_example(in_repo):
    ns = _namespace_with("README.md", "plans")
    assert ns["plans"].action.shape == (ns["B"],)
    assert ns["stage"].field.shape == (200, 200) and bool(ns["stage"].has_goal)


def test_world_example(in_repo):
    ns = _namespace_with("docs/world.md", "frames")
    frames, state, m = ns["frames"], ns["state"], ns["m"]
    assert frames.depth.shape == (4, 120, 160) and float(frames.depth.max()) > 0
    assert [int(a) for a in state.num_steps] == [1, 1, 1, 1]
    assert bool(state.called_stop[3]) and not bool(state.called_stop[0])
    assert float(m.success.sum()) == 0.0  # nobody stopped at a goal after one step


# ------------------------------------------------------------------------------ links and images

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
INLINE_CODE = re.compile(r"`[^`\n]*`")


def _prose(text: str) -> str:
    """The text without fenced blocks and inline code (links there are not links)."""
    return INLINE_CODE.sub("", FENCE.sub("", text))


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    text = FENCE.sub("", page.read_text())
    return {_slug(m.group(1)) for m in re.finditer(r"^#{1,6}\s+(.*?)\s*#*$", text, re.M)}


@pytest.mark.parametrize("name", [_name(p) for p in PAGES + [CHANGELOG]])
def test_relative_links_and_images_exist(name):
    page = REPO / name
    bad = []
    for target in LINK.findall(_prose(page.read_text())):
        if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            bad.append(f"{target} (no file {file})")
        elif anchor and file.suffix == ".md" and anchor not in _anchors(file):
            bad.append(f"{target} (no heading #{anchor} in {file.name})")
    assert not bad, f"{name}: broken links: {bad}"


def test_images_are_small_and_shown():
    images = sorted((DOCS / "images").iterdir())
    assert images, "docs/images holds no picture"
    for image in images:
        assert image.stat().st_size < 300_000, f"{image.name} is over 300 KB"
    readme = _prose(README.read_text())
    assert re.search(r"!\[[^\]]*\]\(docs/images/[^)]+\)", readme), "the README shows no picture"


def test_the_readme_is_a_front_page():
    # what the tool is, set-up, tests, the three uses, results, links: the rest lives in docs/
    assert README.stat().st_size < 10_000, "README.md has grown past a front page; move it to docs/"


def test_every_docs_page_is_linked_from_the_readme():
    linked = {(README.parent / t.partition("#")[0]).resolve()
              for t in LINK.findall(_prose(README.read_text()))}
    missing = [_name(p) for p in DOCS.glob("*.md") if p.resolve() not in linked]
    assert not missing, f"the README links no {missing}"


# ----------------------------------------------------------------------- module and file paths

ROOTS = ("eval", "mvpnav_jax", "perception")
DOTTED = re.compile(r"`((?:%s)(?:\.\w+)+)" % "|".join(ROOTS))
FILE_SUFFIXES = (".py", ".md", ".json", ".jsonl", ".gz", ".yaml", ".png", ".npz")


@functools.lru_cache(maxsize=None)
def _defined(module: Path) -> frozenset[str]:
    """The names a module defines or imports at its top level (read with ast, not imported)."""
    names = set()
    for node in ast.parse(module.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names.update(t.id for t in targets if isinstance(t, ast.Name))
    return frozenset(names)


def _resolves(dotted: str) -> bool:
    """Whether ``a.b.c`` names a module of the repository, or a name defined in one."""
    parts = dotted.split(".")
    path = REPO
    for k, part in enumerate(parts):
        if (path / part / "__init__.py").exists():
            path = path / part
        elif (path / f"{part}.py").exists():
            path, rest = path / f"{part}.py", parts[k + 1:]
            break
        else:
            path, rest = path / "__init__.py", parts[k:]
            break
    else:
        return True
    return not rest or rest[0] in _defined(path)


@functools.lru_cache(maxsize=None)
def _config_keys() -> frozenset[str]:
    """Every dotted key of configs/default.yaml (``perception.oracle`` is a key, not a module)."""
    import yaml

    def walk(tree, prefix):
        for key, value in tree.items():
            yield prefix + key
            if isinstance(value, dict):
                yield from walk(value, prefix + key + ".")

    return frozenset(walk(yaml.safe_load((REPO / "configs" / "default.yaml").read_text()), ""))


@pytest.mark.parametrize("name", [_name(p) for p in PAGES])
def test_module_paths_are_current(name):
    text = (REPO / name).read_text()
    stale = sorted({d for d in DOTTED.findall(text) if not d.endswith(FILE_SUFFIXES)
                    and d not in _config_keys() and not _resolves(d)})
    assert not stale, f"{name} names modules or names that do not exist: {stale}"
    files = re.findall(r"`((?:%s|configs|tests)/[\w./-]*)`" % "|".join(ROOTS), text)
    missing = sorted({f for f in files if not (REPO / f).exists()})
    assert not missing, f"{name} names files that do not exist: {missing}"


# --------------------------------------------------------------------------- mvpnav commands

def _commands(page: Path):
    """(line, argv after ``mvpnav``) of each command in a ```sh or ```bash block."""
    for first, code in _blocks(page, ("sh", "bash", "shell", "console")):
        joined = code.replace("\\\n", " ")
        for k, line in enumerate(joined.splitlines()):
            words = shlex.split(line, comments=True)
            for i, word in enumerate(words):
                if Path(word).name == "mvpnav":
                    yield first + k, words[i + 1:]
                    break


def _parse(argv: list[str]) -> argparse.Namespace:
    """``argv`` as ``mvpnav``'s parser reads it (eval.run.cli.main: key=value may follow options)."""
    from eval.run.cli import _parser

    parser = _parser()
    try:
        args, extra = parser.parse_known_args(argv)
    except SystemExit as exit_:
        raise AssertionError(f"mvpnav {' '.join(argv)}: rejected by the parser") from exit_
    loose = [e for e in extra if e.startswith("-") or "=" not in e]
    assert not loose and (not extra or hasattr(args, "overrides")), \
        f"mvpnav {' '.join(argv)}: unrecognized {loose or extra}"
    return args


def test_the_command_check_rejects_what_the_parser_rejects(capsys):
    with pytest.raises(AssertionError):
        _parse(["no-such-command"])
    with pytest.raises(AssertionError):
        _parse(["eval", "--no-such-flag"])
    _parse(["eval", "--resume", "agent.llm_rating=false"])


@pytest.mark.parametrize("name", [_name(p) for p in PAGES])
def test_mvpnav_commands_parse(name, capsys):
    page = REPO / name
    for line, argv in _commands(page):
        assert argv, f"{name}:{line}: mvpnav without a subcommand"
        args = _parse(argv)
        config = getattr(args, "config", None)
        assert config is None or (REPO / config).exists(), f"{name}:{line}: no config {config}"
        keys = [w.split("=", 1)[0] for w in argv if "=" in w and not w.startswith("-")]
        unknown = [k for k in keys if k not in _config_keys()]
        assert not unknown, f"{name}:{line}: no config key {unknown}"


def test_the_docs_show_commands():
    assert len([c for p in PAGES for c in _commands(p)]) >= 20


# ------------------------------------------------------------------------- benchmark markers

def test_benchmarks_page_has_each_marker_pair_once():
    text = (DOCS / "benchmarks.md").read_text()
    at = []
    for name in BENCHMARKS:
        opened, closed = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
        assert text.count(opened) == 1 and text.count(closed) == 1, name
        start, end = text.index(opened), text.index(closed)
        assert start < end and "|" in text[start:end], f"bench:{name} holds no table"
        at.append(start)
    assert at == sorted(at), "the benchmark tables are not in the order of BENCHMARKS"


def test_mvpnav_bench_report_reads_the_benchmarks_page():
    from eval.bench.report import BENCHMARKS as REPORTED, regions

    assert REPORTED == BENCHMARKS
    page = DOCS / "benchmarks.md"
    assert [r[0] for r in regions(page.read_text(), page)] == list(BENCHMARKS)
