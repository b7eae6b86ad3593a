"""Toy stages for the engine's tests: small, deterministic, instrumented.

Each stage appends "<stage>" to the file named by $TOY_CALL_LOG (when set) so tests can count
how often a stage really ran.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np


class BadToyInput(ValueError):
    exit_code = 2


def _note_call(label: str) -> None:
    path = os.environ.get("TOY_CALL_LOG")
    if path:
        with open(path, "a") as handle:
            handle.write(label + "\n")


def _write_json(path, value) -> None:
    path.write_text(json.dumps(value, sort_keys=True, indent=1))


def make_numbers(ctx):
    import pyarrow as pa
    import pyarrow.parquet as pq

    _note_call(ctx.name)
    rng = np.random.default_rng(ctx.seed)
    count = ctx.cfg.numbers.count
    _ = ctx.cfg.numbers.note  # declared and read; it does not change the bytes
    x = np.arange(count, dtype=np.int64)
    noise = rng.integers(0, 100, size=count)
    table = pa.table({"x": x, "noise": noise})
    pq.write_table(table, ctx.output("table"), compression="zstd")
    ctx.summary["rows"] = int(count)


def raise_to(args):
    value, power = args
    return int(value) ** power


def square(ctx):
    import pyarrow as pa
    import pyarrow.parquet as pq

    _note_call(ctx.name)
    mode = ctx.cfg.square.fail
    if mode == "error":
        raise RuntimeError("square was told to fail")
    if mode == "bad_input":
        raise BadToyInput("square: the input is unusable")
    table = pq.read_table(ctx.input("make_numbers.table"))
    xs = table.column("x").to_pylist()
    power = ctx.cfg.square.power
    ys = ctx.map(raise_to, [(x, power) for x in xs], desc="powers")
    pq.write_table(pa.table({"x": xs, "y": ys}), ctx.output("table"), compression="zstd")
    ctx.summary["total"] = sum(ys)


def train(ctx):
    import pyarrow.parquet as pq

    _note_call(ctx.name)
    ys = pq.read_table(ctx.input("square.table")).column("y").to_pylist()
    width = ctx.cfg.model.width
    weights = [((sum(ys) + i * ctx.cfg.model.depth + ctx.seed) % 997) / 997 for i in range(width)]
    _write_json(ctx.output("weights"), {"width": width, "weights": weights})
    if ctx.has_output("log"):  # a variant may declare this output of its own
        ctx.output("log").write_text(f"width {width}\n")
    ctx.summary["width"] = width


def evaluate(ctx):
    _note_call(ctx.name)
    weights = json.loads(ctx.input("train@${variant}.weights").read_text())["weights"]
    ctx.input("square.table")
    score = sum(w > ctx.cfg.evaluate.threshold for w in weights) / len(weights)
    _write_json(ctx.output("score"), {"variant": ctx.variant, "score": score})
    ctx.summary["score"] = score


def compare(ctx):
    _note_call(ctx.name)
    scores = {}
    for variant in ("small", "large"):
        if ctx.has_input(f"evaluate@{variant}.score"):  # false only for an optional dep left out of the run
            scores[variant] = json.loads(ctx.input(f"evaluate@{variant}.score").read_text())["score"]
    _write_json(ctx.output("table"), scores)


def _one_round(index: int, previous: int, sleep_s: float):
    def compute(folder):
        _note_call(f"rounds:{index}")
        time.sleep(sleep_s)
        (folder / "state.json").write_text(json.dumps({"round": index, "value": previous * 3 + index}))

    return compute


def rounds(ctx):
    _note_call(ctx.name)
    rows = len(ctx.input("make_numbers.table").read_bytes())
    value = rows % 10
    for index in range(ctx.cfg.rounds.count):
        folder = ctx.substep("round", {"round": index, "previous": value}, _one_round(index, value, ctx.cfg.rounds.sleep_s))
        value = json.loads((folder / "state.json").read_text())["value"]
    _write_json(ctx.output("final"), {"value": value})
    ctx.summary["value"] = value


def peek_undeclared(ctx):
    """Reads a key it did not declare: must fail with UndeclaredParamError."""
    return ctx.cfg.model.width
