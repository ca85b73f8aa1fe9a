"""Small helpers shared by the tests of the live system (agents on a blackboard)."""

from __future__ import annotations

import time

import jax.numpy as jnp


def linear_g(latent):
    """A stand-in generator G: a 2-d latent -> 10 numbers, linear (its answers are easy to check)."""
    return jnp.concatenate([latent * 10.0] * 5, axis=-1)


def wait_until(pred, timeout: float = 10.0) -> None:
    """Poll ``pred`` until it holds; AssertionError after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.005)
