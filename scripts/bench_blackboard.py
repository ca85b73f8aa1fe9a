"""Benchmark of the blackboard under stress: many threads writing and reading one block while
event listeners are attached, and a check that no accepted write is lost.

Each of ``--threads`` threads does ``--ops`` operations on the block ``x``, alternately a write of
``(thread, i)`` (priority 0, so every write is accepted) and a read; ``--listeners`` agents list
``x`` in their ``events`` and record every entry they are handed. Checked after each run:

- every accepted write reached every listener exactly once (none lost, none doubled);
- each listener saw the versions 1, 2, ... in order, and each writer's own writes in its order.

Throughput is operations (writes + reads) per second of the writers' wall time, and also counted
up to the moment the last listener had every event (``drained``). The baseline, in the same
process and threads, does the same operations on a plain dict guarded by one ``threading.Lock``
(no versions, no listeners): the floor that any thread-safe store pays in Python. Prints a table
and writes JSON.

    python -m scripts.bench_blackboard [--threads 8] [--ops 10000] [--listeners 2] [--repeats 3]
                                       [--out runs/bench/blackboard.json]
"""

from __future__ import annotations

import argparse
import os
import statistics
import threading
import time
from typing import Any

from oneshot.agents.base import Agent
from oneshot.blackboard import Blackboard

BLOCK = "x"


class EventLog(Agent):
    """Records every entry of its event names, in the order it is handed them."""

    def __init__(self, name: str, events=(BLOCK,)):
        super().__init__(name, events=events)
        self.seen: list = []

    def step(self, wake) -> None:
        self.seen.extend(wake.events)

    def count(self) -> int:
        return len(self.seen)


def _run_threads(threads: int, work) -> float:
    """Start ``threads`` threads running ``work(k)`` together; seconds until all have finished."""
    start = threading.Barrier(threads + 1)
    errors: list[BaseException] = []

    def body(k):
        try:
            start.wait()
            work(k)
        except BaseException as e:  # surfaced below, never swallowed
            errors.append(e)

    pool = [threading.Thread(target=body, args=(k,), name=f"bench-{k}") for k in range(threads)]
    for t in pool:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in pool:
        t.join()
    seconds = time.perf_counter() - t0
    if errors:
        raise errors[0]
    return seconds


def stress(threads: int = 8, ops: int = 10_000, listeners: int = 2, drain_timeout: float = 60.0) -> dict[str, Any]:
    """One stress run of the blackboard; the counts and the checks (see the module docstring).

    Returns:
      ``ops``, ``writes``, ``accepted``, ``reads``, ``seconds`` (writers), ``drained_seconds``
      (until every listener had every event), ``ops_per_s``, ``ops_per_s_drained``, ``lost`` (accepted
      writes some listener never got, summed over listeners), ``duplicated``, ``out_of_order``
      (listeners whose versions or per-writer order broke), ``empty_reads``.
    """
    board = Blackboard()
    logs = [board.add(EventLog(f"listener{j}")) for j in range(listeners)]
    accepted: list[list[int]] = [[] for _ in range(threads)]
    empty_reads = [0] * threads

    def work(k: int) -> None:
        write, read, mine = board.write, board.read, accepted[k]
        writer = f"w{k}"
        empty = 0
        for i in range(ops):
            if i % 2 == 0:
                if write(BLOCK, (k, i), writer=writer):
                    mine.append(i)
            elif read(BLOCK) is None:
                empty += 1
        empty_reads[k] = empty

    with board:
        seconds = _run_threads(threads, work)
        t_end = time.perf_counter()
        total = sum(len(a) for a in accepted)
        deadline = time.monotonic() + drain_timeout
        while any(log.count() < total for log in logs) and time.monotonic() < deadline:
            time.sleep(0.0005)
        drained = seconds + (time.perf_counter() - t_end)
    writes = threads * ((ops + 1) // 2)
    lost = duplicated = out_of_order = 0
    for log in logs:
        got = [e.value for e in log.seen]
        expected = {(k, i) for k in range(threads) for i in accepted[k]}
        seen = set(got)
        lost += len(expected - seen)
        duplicated += len(got) - len(seen)
        in_order = [e.version for e in log.seen] == list(range(1, len(log.seen) + 1))
        for k in range(threads):
            in_order &= [i for kk, i in got if kk == k] == accepted[k]
        out_of_order += not in_order
    assert not board.errors, board.errors
    return {
        "threads": threads, "ops_per_thread": ops, "listeners": listeners,
        "ops": threads * ops, "writes": writes, "accepted": total, "reads": threads * ops - writes,
        "seconds": seconds, "drained_seconds": drained,
        "ops_per_s": threads * ops / seconds, "ops_per_s_drained": threads * ops / drained,
        "lost": lost, "duplicated": duplicated, "out_of_order": out_of_order,
        "empty_reads": sum(empty_reads),
    }


def baseline(threads: int = 8, ops: int = 10_000) -> dict[str, Any]:
    """The same operations on a plain dict guarded by one lock (no versions, no listeners)."""
    store: dict[str, Any] = {}
    lock = threading.Lock()

    def work(k: int) -> None:
        for i in range(ops):
            if i % 2 == 0:
                with lock:
                    store[BLOCK] = (k, i)
            else:
                with lock:
                    store.get(BLOCK)

    seconds = _run_threads(threads, work)
    return {"threads": threads, "ops_per_thread": ops, "ops": threads * ops, "seconds": seconds,
            "ops_per_s": threads * ops / seconds}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=8)
    p.add_argument("--ops", type=int, default=10_000, help="operations per thread (half writes, half reads)")
    p.add_argument("--listeners", type=int, default=2, help="agents subscribed to every write (events)")
    p.add_argument("--repeats", type=int, default=3, help="runs of each; the table shows medians")
    p.add_argument("--out", default="runs/bench/blackboard.json", help="JSON result path (written atomically)")
    args = p.parse_args(argv)

    from oneshot import io
    from oneshot.errors import InputError
    from scripts.benchutil import machine, print_table

    for name in ("threads", "ops", "listeners", "repeats"):
        if getattr(args, name) < 1:
            raise SystemExit(f"bench_blackboard: --{name} must be >= 1, got {getattr(args, name)}")
    try:
        io.check_output_file(args.out, "--out")
    except InputError as e:
        raise SystemExit(f"bench_blackboard: {e}") from None

    runs = {"blackboard": [], "dict + lock (baseline)": []}
    for _ in range(args.repeats):  # interleaved, so both see the same machine load
        runs["dict + lock (baseline)"].append(baseline(args.threads, args.ops))
        runs["blackboard"].append(stress(args.threads, args.ops, args.listeners))

    base = statistics.median(r["ops_per_s"] for r in runs["dict + lock (baseline)"])
    rows = []
    for method, rs in runs.items():
        bb = method == "blackboard"
        rate = statistics.median(r["ops_per_s"] for r in rs)
        rows.append({
            "method": method, "threads": args.threads, "ops": rs[0]["ops"],
            "listeners": args.listeners if bb else 0,
            "ops_per_s": rate,
            "ops_per_s_drained": statistics.median(r["ops_per_s_drained"] for r in rs) if bb else "",
            "ratio": rate / base,
            "lost": sum(r["lost"] for r in rs) if bb else "",
            "out_of_order": sum(r["out_of_order"] for r in rs) if bb else "",
        })
    info = machine()
    load = os.getloadavg() if hasattr(os, "getloadavg") else None  # other work on the cores skews threads
    info["load_average_1_5_15"] = load
    print(f"blackboard stress: {args.threads} threads x {args.ops} ops (alternate write/read of one block), "
          f"{args.listeners} event listeners; median of {args.repeats} runs on {info['processor']} "
          f"({info['cpu_count']} cores" + (f", load average {load[0]:.1f})" if load else ")"))
    print_table(rows, ["method", "threads", "ops", "listeners", "ops_per_s", "ops_per_s_drained", "ratio",
                       "lost", "out_of_order"])
    bad = [r for r in runs["blackboard"] if r["lost"] or r["duplicated"] or r["out_of_order"]]
    print("events: " + ("NONE LOST, every writer's order kept" if not bad else
                        f"{len(bad)} run(s) lost, doubled or reordered events"))
    io.write_json(args.out, {"benchmark": "blackboard", "machine": info, "args": vars(args), "rows": rows,
                             "runs": runs})
    print(f"wrote {args.out}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
