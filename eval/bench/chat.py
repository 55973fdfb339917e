"""``mvpnav bench chat``: the chat backend against a real language model, side by side with the
co-occurrence prior on the same episodes.

The local model (``eval.run.local_llm``: llama-cpp-python's server with SmolLM2-135M; ``make
llm``) is started on a free port; then, in this process and on the same episodes, seed and
batch: an eval with the prior (it also compiles the kernels, so the chat runs start warm) and one
eval with the chat backend per ``concurrency``. Each run's episodes per hour (start-up included),
SR and SPL, and the client's requests: the share of valid replies, latency per request (median and
95th percentile), fallbacks and failed attempts by reason. Whether the chat runs' records agree
(the same replies at temperature 0, whatever the order they came back in) is reported too.
Writes ``--out``/chat.json.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from eval.bench.report import chat_table
from eval.bench.stamp import describe, write_result

__all__ = ["run"]

# what an episode's record keeps that a timing-independent run repeats exactly
_SAME = ("success", "spl", "num_steps", "path_length", "actions", "stages", "fallbacks")


def _run(cfg, out: Path) -> tuple[dict, list[dict]]:
    from eval.run.evaluate import run_eval

    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, out=str(out)))
    summary = run_eval(cfg, progress=False)
    records = [json.loads(line) for line in (out / "episodes.jsonl").open()]
    return summary, sorted(records, key=lambda r: (r["scene_id"], r["episode_id"]))


def _row(backend: str, concurrency: int | None, summary: dict) -> dict:
    run = summary["run"]
    return {"backend": backend, "concurrency": concurrency,
            "episodes": run["episodes_run"], "wall_s": run["wall_s"],
            "episodes_per_hour": run["episodes_per_hour"], "sr": summary["success"],
            "spl": summary["spl"], "errors": summary["num_errors"],
            "requests": run["reasoning"]}


def run(cfg, concurrency: tuple[int, ...] = (1, 8), out: Path = Path("bench-results/chat"),
        threads: int | None = None) -> dict:
    """Run the comparison (see the module docstring) on ``cfg``'s episodes; print the table,
    write ``out/chat.json``; return it."""
    from eval.run import local_llm

    why = local_llm.missing()
    if why:
        raise RuntimeError(f"bench chat: no local language model: {why}")
    out = Path(out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    prior_cfg = dataclasses.replace(cfg, reasoning=dataclasses.replace(
        cfg.reasoning, backend="cooccurrence"))
    summary, _ = _run(prior_cfg, out / "cooccurrence")
    rows = [_row("cooccurrence", None, summary)]
    chat_records = []
    with local_llm.LocalServer(threads=threads, log=out / "server.log") as server:
        for c in concurrency:
            chat = dataclasses.replace(cfg.reasoning.chat, base_url=server.base_url,
                                       model=server.model, concurrency=c)
            chat_cfg = dataclasses.replace(cfg, reasoning=dataclasses.replace(
                cfg.reasoning, backend="chat", chat=chat))
            summary, records = _run(chat_cfg, out / f"chat-{c}")
            rows.append(_row("chat", c, summary))
            chat_records.append([{k: r.get(k) for k in _SAME} for r in records])
    same = all(r == chat_records[0] for r in chat_records[1:])
    result = {"model": f"{local_llm.MODEL_FILE} (llama-cpp-python server, {server.threads} "
                       "threads)",
              "episodes": cfg.run.episodes, "batch_size": cfg.run.batch_size,
              "seed": cfg.run.seed, "scenes": cfg.run.scenes,
              "max_steps": cfg.protocol.max_steps,
              "timeout_s": cfg.reasoning.chat.timeout, "rows": rows, "chat_records_agree": same}
    write_result(out / "chat.json", result)
    print(f"\n{describe(result['stamp'])}\n\n{chat_table(result)}")
    return result
