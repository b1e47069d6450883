"""photojax.runtime's compilation cache: off when asked, bounded and locked when on, and shared
by processes that run at the same time without a crash or a wrong answer."""
import os
import subprocess
import sys

from photojax import runtime

_JOB = """
import sys
import jax, jax.numpy as jnp
from photojax import runtime
path = runtime.enable_compilation_cache()
assert path == sys.argv[1], path
assert jax.config.jax_compilation_cache_max_size == runtime.CACHE_MAX_BYTES
f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) ** 2))
print(float(f(jnp.arange(64.0))[-1]))
"""


def test_cache_off(monkeypatch):
    for off in ("none", "off", ""):
        monkeypatch.setenv("PHOTOJAX_CACHE_DIR", off)
        assert runtime.enable_compilation_cache() is None


def _run(folder, n):
    env = dict(os.environ, PHOTOJAX_CACHE_DIR=str(folder), JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen([sys.executable, "-c", _JOB, str(folder)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(n)]
    outs = [p.communicate(timeout=300) for p in procs]
    return [(p.returncode, *o) for p, o in zip(procs, outs)]


def test_cache_shared_by_concurrent_processes(tmp_path):
    folder = tmp_path / "jax"
    first = _run(folder, 3)  # three processes write the same entries at once
    again = _run(folder, 2)  # two read them back at once
    for rc, _, err in first + again:
        assert rc == 0, err[-2000:]
    values = {float(out.split()[-1]) for _, out, _ in first + again}
    assert len(values) == 1  # every process, compiled or loaded from the cache, gives the same sum
    entries = [p for p in folder.iterdir() if not p.name.startswith(".")]
    assert entries, "nothing was cached"
    assert (folder / ".lockfile").exists()  # JAX's LRU mode: reads and writes under a file lock
