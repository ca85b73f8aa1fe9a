import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

from oneshot import compilation  # noqa: E402  (after the environment it reads)

# The suite's own processes use JAX's persistent compilation cache in the project's cache folder, as
# the CLI (and so every command a test runs) does, but only for programs that take 1 s or more to
# compile (JAX's default; the CLI keeps every one): writing every small program cost more than it
# saved on an empty cache (a subset of 24 tests, cold: 104 s off, 120 s caching all, 91 s caching
# those; warm: 38 s and 59 s). A program one process compiled is then loaded by the other worker
# and by later runs. ONESHOT_COMPILATION_CACHE=0 turns it off here too. It must be on before the
# first JAX computation of the process, hence here, before any test module is imported.
compilation.enable(min_compile_seconds=1.0)  # JAX's own default floor


def pytest_collection_modifyitems(config, items):
    """The files that hold a ``slow`` test run first, each file's tests kept together and in order.

    The README's command spreads whole files over the workers (``--dist loadfile``) in collection
    order (``--no-loadscope-reorder``). xdist's own order, the files with the most tests first,
    leaves the few-test files of minute-long end-to-end runs to the end, where one worker runs them
    while the other has finished: on the 2-core VM that tail was about 100 s of a 1,020 s suite.
    Started first, the long files overlap everything else and the short ones even out the end."""
    slow = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow)  # a stable sort: files stay whole and in order
