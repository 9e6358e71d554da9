"""shc: safe, comfortable humanoid control (README.md).

Importing shc sets one XLA flag on CPU-only installs before JAX starts (a workaround for
a deadlock of vmapped MJX steps on the CPU; :mod:`shc.xla_cpu` says what and why).
"""

from shc import xla_cpu as _xla_cpu

_xla_cpu.apply()
