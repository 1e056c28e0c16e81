"""The base commands a controller has published, to replay the motion between two image stamps.

Each command [v, omega_r] (m/s, rad/s) applies from its start (ns, the node clock
when it was published, never before the image stamp it answers) until the next
one; before the first, the base stands.  :meth:`CommandHistory.motion` cuts them
into the piecewise-constant segments [(v, omega_r, dt), ...] that drove the base
between two stamps, what the landmark filter predicts with.
"""

KEEP = 200          # commands kept (several seconds at any control rate)


class CommandHistory:
    """Published base commands by start time (module docstring)."""

    def __init__(self, keep=KEEP):
        self.keep = int(keep)
        self.entries = []                        # (start_ns, v, omega_r), start non-decreasing

    def add(self, start_ns, v, omega_r):
        """Record a command applied from start_ns (ns); a start before the newest one is moved to it."""
        start_ns = int(start_ns)
        if self.entries and start_ns < self.entries[-1][0]:
            start_ns = self.entries[-1][0]
        self.entries.append((start_ns, float(v), float(omega_r)))
        del self.entries[:-self.keep]

    def motion(self, from_ns, to_ns):
        """Segments [(v, omega_r, dt s), ...] applied over [from_ns, to_ns] (ns); [] if to <= from."""
        out = []
        if to_ns <= from_ns:
            return out
        v, w, t = 0.0, 0.0, from_ns
        for start, v_next, w_next in self.entries:
            if start <= from_ns:
                v, w = v_next, w_next
                continue
            if start >= to_ns:
                break
            out.append((v, w, (start - t) * 1e-9))
            v, w, t = v_next, w_next, start
        out.append((v, w, (to_ns - t) * 1e-9))
        return [segment for segment in out if segment[2] > 0]
