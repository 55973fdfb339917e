"""eval.run.compile_log: the end times of this process's compilations."""
import time

import jax
import jax.numpy as jnp

from eval.run import compile_log


def test_a_compilation_is_logged_at_its_end_and_a_cached_call_is_not():
    compile_log.start()
    compile_log.start()  # once per process: a second listener would log each compilation twice
    x = jnp.arange(7.0).block_until_ready()
    before = time.time()
    f = jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.25)  # a program no other test compiles
    f(x).block_until_ready()
    after = time.time()
    logged = compile_log.times(before)
    assert len(logged) == 1 and before <= logged[0] <= after
    f(x).block_until_ready()  # the compiled program again: nothing new
    assert compile_log.times(before) == logged
