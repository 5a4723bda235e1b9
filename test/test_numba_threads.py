"""numba's handler registry must not change once threads use the kernels.

A kernel's first call imports numba modules that register typeof handlers;
a thread typing arguments at that moment fails with "dictionary changed size
during iteration" (seen: linac_sim's linear-model builder beside its pulse
loop, a fresh process). Importing the engine must already have registered
everything a pulse and a model build need."""
from __future__ import annotations

import subprocess
import sys

import ros_helpers

SCRIPT = """
from numba.core.typing.typeof import typeof_impl
from clic_vacc.engine.machine import Machine
known = set(typeof_impl.registry)
m = Machine("A", seed=1)
m.pulse()
m.conditions.linear(m.condition)
print("new handlers:", sorted(c.__name__ for c in set(typeof_impl.registry) - known))
"""


def test_no_typeof_handler_is_registered_after_the_engine_is_imported():
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600,
                          env=ros_helpers.base_env())
    assert done.returncode == 0, done.stderr
    assert "new handlers: []" in done.stdout, done.stdout
