"""A person's body landmarks from an image, offline: BlazePose's models (``model``: the files, taken
from a wheel of the package registry once, checked by SHA-256) run by ``blazepose``."""
