import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def pytest_collection_modifyitems(config, items):
    """The files that hold a ``slow`` test run first, each file's tests kept together and in order.

    The README's command spreads whole files over the workers (``--dist loadfile``) in collection
    order (``--no-loadscope-reorder``). xdist's own order, the files with the most tests first,
    leaves the few-test files of minute-long end-to-end runs to the end, where one worker runs them
    while the other has finished: on the 2-core VM that tail was about 100 s of a 1,020 s suite.
    Started first, the long files overlap everything else and the short ones even out the end."""
    slow = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow)  # a stable sort: files stay whole and in order
