"""The machine a command runs on, as far as a row's last bits depend on it: the CPU
and the XLA flags in effect (`jaxadapt.cli` sets some itself; a sweep's manifest
records the rest, `jaxadapt.sweep.store.host`)."""

import os
import platform

#: the XLA flags the `jaxadapt` command sets itself, before jax starts
OWN_XLA_FLAGS = ("xla_force_host_platform_device_count", "xla_cpu_prefer_vector_width")


def cpu() -> tuple[str, set[str]]:
    """The CPU's model name and its instruction-set flags, from /proc/cpuinfo (the
    architecture's name and no flags where that cannot be read)."""
    model, flags = platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = (part.strip() for part in line.partition(":"))
                if key == "model name":
                    model = value
                elif key == "flags":
                    flags = set(value.split())
                    break
    except OSError:  # not Linux
        pass
    return model, flags


def other_xla_flags() -> list[str]:
    """The entries of `XLA_FLAGS` other than the command's own (`OWN_XLA_FLAGS`), sorted."""
    own = tuple(f"--{name}=" for name in OWN_XLA_FLAGS)
    return sorted(f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(own))
