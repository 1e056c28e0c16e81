"""Faults injected into the feature stream, for testing the closed loop (no ROS import).

:class:`FaultInjector` takes the feature messages of a run one by one, each tagged
with its step k (stamp / T_s), and returns what a faulty link delivers for it,
with the stamp of step k.  Per message, in this order:

- delay: the features delivered at step k are those received for step
  k - ``delay_steps`` (the newest received step at or before it; the first step's
  while the run is younger than the delay), a pipeline latency that the stamps do
  not show: the controller pairs them with the pan angle and obstacles of step k;
- dropped with probability ``drop_probability``: nothing delivered;
- Gaussian noise: ``pixel_noise_std`` (px) added to every X and Y, every depth z
  multiplied by 1 + ``depth_noise_fraction`` N(0, 1);
- at the steps of ``nan_steps`` every X and Y is NaN (depths kept);
- at the steps of ``short_steps`` the last point is removed (3 points instead of 4).

Every message of a step is a new trial: the random draws depend only on
(``seed``, k, n) where n counts the earlier messages of step k (a lockstep
simulator publishes a step again when it got no answer), so the same seed
gives the same faults whatever else happened.
"""

from collections import Counter
from dataclasses import dataclass

import numpy as np

PREFIX = 'fault_injector.'
FAULT_PARAMETERS = ('drop_probability', 'pixel_noise_std', 'depth_noise_fraction', 'delay_steps',
                    'nan_steps', 'short_steps', 'seed')
COUNTS = ('received', 'delivered', 'dropped', 'noisy', 'nan', 'short', 'delayed')


@dataclass(frozen=True)
class FaultSettings:
    """What to inject; the defaults inject nothing (a pass-through)."""

    drop_probability: float = 0.0        # per message, [0, 1]
    pixel_noise_std: float = 0.0         # px, std of the noise on X and Y
    depth_noise_fraction: float = 0.0    # std of the relative depth error (0.05: 5 %)
    delay_steps: int = 0                 # steps of latency
    nan_steps: tuple = ()                # steps k whose X, Y become NaN
    short_steps: tuple = ()              # steps k that lose their last point
    seed: int = 0

    @classmethod
    def from_params(cls, params):
        """Settings from the scenario parameters ``fault_injector.*`` (validated by the scenario)."""
        values = {name: params[PREFIX + name] for name in FAULT_PARAMETERS}
        values['nan_steps'] = tuple(values['nan_steps'])
        values['short_steps'] = tuple(values['short_steps'])
        return cls(**values)

    @property
    def active(self):
        """True when anything would be injected."""
        return bool(self.drop_probability > 0 or self.pixel_noise_std > 0 or self.depth_noise_fraction > 0
                    or self.delay_steps > 0 or self.nan_steps or self.short_steps)


@dataclass
class Delivery:
    """What the injector delivers for a message of step k.

    features (Nv', 2) px and depth (Nv',) m, measured at step ``source`` (k - delay);
    ``faults`` names what was injected ('dropped', 'noisy', 'nan', 'short', 'delayed');
    features and depth are None when the message was dropped.
    """

    step: int
    source: int
    features: object
    depth: object
    faults: tuple


class FaultInjector:
    """Applies :class:`FaultSettings` to a stream of feature sets; see the module docstring.

    ``counts``: messages received and delivered, and how many were dropped, noisy,
    NaN, short or delayed.
    """

    def __init__(self, settings=None):
        self.settings = settings or FaultSettings()
        self.counts = dict.fromkeys(COUNTS, 0)
        self._trials = Counter()              # messages seen per step
        self._history = {}                    # step -> (features, depth) first received

    def push(self, step, features, depth):
        """Take a message of step k (features (Nv, 2) px, depth (Nv,) m); returns its :class:`Delivery`."""
        s, step = self.settings, int(step)
        trial = self._trials[step]
        self._trials[step] += 1
        self.counts['received'] += 1
        features = np.array(features, dtype=float).reshape(-1, 2)
        depth = np.array(depth, dtype=float).reshape(-1)
        self._history.setdefault(step, (features, depth))
        earlier = [k for k in self._history if k <= step - s.delay_steps]
        source = max(earlier) if earlier else min(self._history)
        for k in [k for k in self._history if k < source]:
            del self._history[k]                  # nothing older can be asked for again
        features, depth = (a.copy() for a in self._history[source])
        rng = np.random.default_rng([int(s.seed), step, trial])
        dropped = rng.random() < s.drop_probability
        noise_xy = rng.standard_normal(features.shape)
        noise_z = rng.standard_normal(depth.shape)
        faults = ['delayed'] if s.delay_steps > 0 else []
        if dropped:
            features = depth = None
            faults.append('dropped')
        else:
            if s.pixel_noise_std > 0 or s.depth_noise_fraction > 0:
                features += s.pixel_noise_std * noise_xy
                depth *= 1.0 + s.depth_noise_fraction * noise_z
                faults.append('noisy')
            if step in s.nan_steps:
                features[:] = np.nan
                faults.append('nan')
            if step in s.short_steps and len(features):
                features, depth = features[:-1], depth[:-1]
                faults.append('short')
            self.counts['delivered'] += 1
        for name in faults:
            self.counts[name] += 1
        return Delivery(step, source, features, depth, tuple(faults))
