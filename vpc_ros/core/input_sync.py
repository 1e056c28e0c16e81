"""Joining inputs that come at their own rates: joint angles and obstacles at an image stamp.

Stamps are integer nanoseconds (the lockstep case, every input at the image's own stamp,
gives back the stored value bit for bit); angles rad, velocities rad/s, obstacles [x, y, r]
(m) in the robot frame.  Nothing here raises on bad input: a refusal is a one-line reason,
counted (``refused``).  :class:`JointHistory` answers a joint's angle at a stamp (exact at a
held one, interpolated between two at most ``max_gap`` apart, extrapolated with the reported
velocity for at most ``tolerance`` s; refused otherwise); samples only grow forwards (an
out-of-order one is refused, an exact repeat is a duplicate).  :class:`ObstacleHistory` keeps
the newest obstacles message and answers it unless it is more than ``timeout`` s older than
the image.  What is refused and why: docs/interface.md, "Nodes and topics".
"""

import bisect
import math
from collections import deque

import numpy as np

NS = 1_000_000_000
DUPLICATE = 'duplicate'   # the outcome of an exact repeat of the newest sample
KEEP = 256          # samples per joint: 2.5 s at 100 Hz, far more than any feature latency


def _seconds(ns):
    return ns / NS


class JointHistory:
    """Recent samples of the joints ``names``; see the module docstring.

    tolerance: s, longest extrapolation beyond the newest sample; max_gap: s, widest
    interval between two samples that is interpolated (None: 2 x tolerance).
    """

    def __init__(self, names, tolerance, max_gap=None, keep=KEEP):
        self.names = tuple(names)
        self.tolerance = float(tolerance)
        self.max_gap = 2.0 * self.tolerance if max_gap is None else float(max_gap)
        self._stamps = {n: deque(maxlen=keep) for n in self.names}     # ns, increasing
        self._samples = {n: deque(maxlen=keep) for n in self.names}    # (position, velocity)
        self.refused = 0            # messages or samples refused
        self.ignored = 0            # valid messages without any tracked joint
        self.duplicates = 0         # exact repeats of the newest sample of a joint

    def newest(self, name):
        """Stamp (ns) of the newest sample of ``name``, or None."""
        stamps = self._stamps[name]
        return stamps[-1] if stamps else None

    def add(self, stamp_ns, names, positions, velocities=(), efforts=()):
        """Take one joint_states message; returns (names stored, [reasons of the refusals]).

        A valid message that carries none of the tracked joints is counted in ``ignored``.
        """
        try:
            reason = self._check_message(stamp_ns, names, positions, velocities, efforts)
        except TypeError as exc:        # not sequences / not a number: no ROS message does that
            reason = f'malformed message: {exc}'
        if reason:
            self.refused += 1
            return [], [reason]
        stored, reasons, tracked = [], [], False
        for i, name in enumerate(names):
            if name not in self._stamps:
                continue
            tracked = True
            why = self._store(name, stamp_ns, positions[i], velocities[i] if len(velocities) else 0.0)
            if why is DUPLICATE:
                self.duplicates += 1
            elif why:
                self.refused += 1
                reasons.append(why)
            else:
                stored.append(name)
        if not tracked:
            self.ignored += 1
        return stored, reasons

    @staticmethod
    def _check_message(stamp_ns, names, positions, velocities, efforts):
        if stamp_ns < 0:
            return f'negative stamp {_seconds(stamp_ns):.9f} s'
        n = len(names)
        if len(positions) != n:
            return f'{len(positions)} positions for {n} names'
        for field, values in (('velocities', velocities), ('efforts', efforts)):
            if len(values) not in (0, n):
                return f'{len(values)} {field} for {n} names (allowed: 0 or {n})'
        if len(set(names)) != n:
            return 'a joint name is listed twice'
        return None

    def _store(self, name, stamp_ns, position, velocity):
        try:
            position, velocity = float(position), float(velocity)
        except (TypeError, ValueError):
            return f"'{name}': position or velocity is not a number"
        if not math.isfinite(position):
            return f"'{name}': non-finite position {position}"
        if not math.isfinite(velocity):
            return f"'{name}': non-finite velocity {velocity}"
        newest = self.newest(name)
        if newest == stamp_ns and self._samples[name][-1] == (position, velocity):
            return DUPLICATE
        if newest is not None and stamp_ns <= newest:
            word = 'repeated' if stamp_ns == newest else 'older'
            return (f"'{name}': {word} stamp {_seconds(stamp_ns):.9f} s (newest held "
                    f'{_seconds(newest):.9f} s)')
        self._stamps[name].append(stamp_ns)
        self._samples[name].append((position, velocity))
        return None

    def at(self, name, stamp_ns):
        """(angle rad, '') of ``name`` at ``stamp_ns``, or (None, reason); never raises."""
        stamps = self._stamps.get(name)
        if not stamps:
            return None, f"waiting for joint_states '{name}'"
        samples = self._samples[name]
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            return samples[i][0], ''
        if i == 0:
            return None, (f"joint_states '{name}': image stamp {_seconds(stamp_ns):.3f} s is before "
                          f'the oldest held sample ({_seconds(stamps[0]):.3f} s)')
        if i == len(stamps):
            ahead = _seconds(stamp_ns - stamps[-1])
            if ahead > self.tolerance:
                return None, (f"joint_states '{name}' older than {self.tolerance} s "
                              f'({ahead:.3f} s before the image)')
            position, velocity = samples[-1]
            return position + velocity * ahead, ''
        t0, t1 = stamps[i - 1], stamps[i]
        gap = _seconds(t1 - t0)
        if gap > self.max_gap:
            return None, (f"joint_states '{name}': gap of {gap:.3f} s around the image stamp "
                          f'(> {self.max_gap} s)')
        (p0, _), (p1, _) = samples[i - 1], samples[i]
        return p0 + (p1 - p0) * ((stamp_ns - t0) / (t1 - t0)), ''


def check_circles(circles):
    """Circles (No, 3) [x, y, r] (m) as a float array, or a reason (str) why they are unusable."""
    try:
        circles = np.asarray(circles, dtype=float).reshape(-1, 3)
    except (TypeError, ValueError):
        return 'obstacles are not a list of [x, y, r]'
    if not np.all(np.isfinite(circles)):
        return 'non-finite obstacle position or radius'
    if np.any(circles[:, 2] <= 0):
        return 'obstacle radius <= 0'
    return circles


class ObstacleHistory:
    """The newest obstacles message, answered at an image stamp; see the module docstring.

    timeout: s, largest age (image stamp - obstacles stamp) of usable obstacles.
    """

    def __init__(self, timeout):
        self.timeout = float(timeout)
        self.stamp = None           # ns of the newest accepted message
        self.circles = None
        self.refused = 0

    def add(self, stamp_ns, circles):
        """Take one obstacles message; returns '' or the reason it was refused."""
        reason = ''
        checked = check_circles(circles)
        if stamp_ns < 0:
            reason = f'negative stamp {_seconds(stamp_ns):.9f} s'
        elif isinstance(checked, str):
            reason = checked
        elif self.stamp is not None and stamp_ns < self.stamp:
            reason = f'older stamp {_seconds(stamp_ns):.9f} s (newest held {_seconds(self.stamp):.9f} s)'
        if reason:
            self.refused += 1
            return reason
        self.stamp, self.circles = stamp_ns, checked
        return ''

    def at(self, stamp_ns):
        """(circles (No, 3), '') usable at the image stamp, or (None, reason); never raises."""
        if self.stamp is None:
            return None, 'waiting for obstacles'
        age = _seconds(stamp_ns - self.stamp)
        if age > self.timeout:
            return None, f'obstacles older than {self.timeout} s ({age:.3f} s before the image)'
        return self.circles, ''
