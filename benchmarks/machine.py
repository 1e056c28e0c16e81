"""The machine a benchmark runs on: one line naming it, and the hypervisor steal of a span.

Every benchmark prints machine() first and reports steal next to its timed figures;
this leaf module is what they share (it imports nothing of the project).
"""

import os
import platform
import time

import numpy as np


def machine(cpuinfo='/proc/cpuinfo'):
    """One line naming the CPU, core count and library versions.

    On Linux the CPU is the first processor's model name with its family, model and
    clock (MHz) from ``cpuinfo``: machines sold under one name ("AMD EPYC") differ
    by up to 2x in these benchmarks, and these tell them apart.
    """
    cpu = platform.processor() or platform.machine()
    info = {}
    try:
        with open(cpuinfo, encoding='utf-8') as stream:
            for line in stream:
                key, _, value = line.partition(':')
                if not key.strip():
                    break                        # the end of the first processor's block
                info.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    if 'model name' in info:
        details = [f'{name} {info[key]}' for name, key in (('family', 'cpu family'), ('model', 'model'))
                   if key in info]
        if 'cpu MHz' in info:
            details.append(f'{float(info["cpu MHz"]):.0f} MHz')
        cpu = info['model name'] + (f' ({", ".join(details)})' if details else '')
    return f'{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}'


def steal_mark(path='/proc/stat'):
    """(hypervisor steal time of all CPUs so far in s, time.monotonic()): None off Linux.

    Steal is the time a virtual machine's CPU wanted to run while the hypervisor ran
    something else (the eighth field of the ``cpu`` line of /proc/stat, in clock ticks);
    it slows every timed figure of that moment.
    """
    try:
        with open(path, encoding='ascii') as stream:
            fields = stream.readline().split()
        return int(fields[8]) / os.sysconf('SC_CLK_TCK'), time.monotonic()
    except (OSError, ValueError, IndexError):
        return None


def steal_percent(since, now=None):
    """Steal from ``since`` to ``now`` (steal_mark()s; default: now) in % of one CPU's time, or None."""
    now = steal_mark() if now is None else now
    if since is None or now is None or now[1] <= since[1]:
        return None
    return 100.0 * (now[0] - since[0]) / (now[1] - since[1])


def steal_text(percent):
    """A steal_percent() for the tables."""
    return 'unknown' if percent is None else f'{percent:.1f} % of a CPU'
