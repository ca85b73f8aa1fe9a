"""The persistent compilation cache: a second process loads what the first compiled; a corrupt
entry is a warning and a fresh compile, never a crash; the environment variable turns it off; the
folder depends on the JAX version and the host CPU."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from oneshot import compilation

ROOT = Path(__file__).resolve().parents[1]

PROBE = r"""
import sys, jax, jax.numpy as jnp
from oneshot import compilation
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
folder = compilation.enable(sys.argv[1] if len(sys.argv) > 1 else None)
x = jnp.ones((8, 8))
with compilation.CompileCounter() as counter:
    y = jax.jit(lambda x: jnp.sin(x) @ x.T + 3.0)(x)
print("COUNTER", counter.requested, counter.compiled, counter.cache_hits)
print("RESULT", float(y.sum()), sum(e.endswith("cache_hits") for e in events),
      sum(e.endswith("cache_misses") for e in events), folder)
"""


def _probe(tmp_path: Path, *args: str, env: dict | None = None) -> tuple[float, int, int, str, str]:
    script = tmp_path / "probe.py"
    script.write_text(PROBE)
    # the child starts with the cache switched on whatever the suite runs with (env may turn it off)
    inherited = {k: v for k, v in os.environ.items() if k != compilation.ENV}
    full_env = {**inherited, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu", **(env or {})}
    r = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, env=full_env,
                       cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    line = next(x for x in r.stdout.splitlines() if x.startswith("RESULT"))
    _, value, hits, misses, folder = line.split(maxsplit=4)
    counter = next(x for x in r.stdout.splitlines() if x.startswith("COUNTER")).split()[1:]
    return float(value), int(hits), int(misses), folder, r.stderr, tuple(int(c) for c in counter)


def test_second_process_hits_and_a_corrupt_entry_is_a_warning(tmp_path):
    folder = tmp_path / "cache"
    value, hits, misses, _, _, counted = _probe(tmp_path, str(folder))
    assert hits == 0 and misses >= 1
    assert counted == (1, 1, 0)  # the one jitted function inside the counter: compiled
    entries = sorted(p for p in folder.iterdir() if p.is_file())
    assert entries  # every executable is written, however small
    again, hits2, misses2, _, _, counted = _probe(tmp_path, str(folder))
    assert again == value and hits2 == misses and misses2 == 0
    assert counted == (1, 0, 1)  # ... and loaded from the cache the second time
    for p in entries:  # corrupt or foreign entries: the same names, other bytes
        p.write_bytes(b"not an executable")
    third, hits3, misses3, _, err, _ = _probe(tmp_path, str(folder))
    assert third == value and hits3 == 0 and misses3 == misses
    assert "persistent compilation cache" in err.lower()


def test_environment_variable_turns_the_cache_off_and_the_default_folder_is_in_the_project_cache(tmp_path):
    off = _probe(tmp_path, env={compilation.ENV: "0", "ONESHOT_CACHE": str(tmp_path / "c")})
    assert off[3] == "None" and not (tmp_path / "c" / "jax").exists()
    on = _probe(tmp_path, env={"ONESHOT_CACHE": str(tmp_path / "c")})
    assert Path(on[3]).parent == tmp_path / "c" / "jax" and any(Path(on[3]).iterdir())


def test_key_depends_on_the_jax_version_and_the_host(monkeypatch):
    import jax

    base = compilation.cache_key()
    monkeypatch.setattr(jax, "__version__", jax.__version__ + ".other")
    assert compilation.cache_key() != base
    monkeypatch.undo()
    monkeypatch.setattr(compilation, "host_signature", lambda: "x86_64|another CPU|avx2")
    assert compilation.cache_key() != base
    assert "|" in compilation.host_signature()
