"""Registration of slices that arrive one at a time (:class:`PairRegistrar`, for :mod:`hdrsff.stream`).

Each slice is registered to the previous one with the pair step of the stack registration, and,
when asked, the chain is tested for motion as it grows (:class:`hdrsff.align.motion.ChainTest`).
"""
from __future__ import annotations

import cv2
import numpy as np

from .models import MODELS, _rescale
from .motion import ChainTest
from .pair import _coarse_pair, _fine_pair, _short
from .phase_correlation import _MIN_PHASE_RESPONSE, _phase_shift
from .prepare import _WINDOW, _grey, _prepare, _resize, _slice_options


class PairRegistrar:
    """Chained registration of slices that arrive one at a time (:mod:`hdrsff.stream`).

    :meth:`push` registers each slice to the previous one -- the pair step of
    :func:`hdrsff.align.estimate_alignment` (phase correlation, then the blur-equalised
    Gauss-Newton fit at the working size of at most ``max_size`` px) -- keeping the prepared
    previous slice, so every slice is prepared once.  No flat-region weights and no stack-wide fit
    of the magnification (they need the whole stack).  ``linear`` images: linear light (radiance).
    """

    def __init__(self, *, model: str = "similarity", max_size: int = 512, equalise: bool = True,
                 iterations: int = 10, max_blur: float = 3.0, robust: float = 2.0, still_px: float | None = None):
        if model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, not {model!r}")
        self.model, self.max_size, self.equalise = model, int(max_size), bool(equalise)
        # still_px: test the chain for motion as it grows (hdrsff.align.motion.ChainTest); :attr:`moving`
        # says whether the stack has been found moving (always True without the test)
        self.still_px = None if still_px is None else float(still_px)
        self.test = None
        self.count = 0
        self.iterations, self.robust = int(iterations), float(robust)
        self.opts = _slice_options(max_blur if equalise else 0.0)
        if not equalise:
            self.opts["ladder_levels"] = 0
        self.prev = None
        self.norm = None
        self.shape = None

    def push(self, linear):
        """Register ``linear`` (H, W[, 3]) to the previous slice: ``(M, info)`` with ``M`` the map from
        the previous slice's pixel grid to this one's (full resolution), or ``(None, None)`` for the
        first slice."""
        g = _grey(linear)
        if self.shape is None:
            self.shape = g.shape
        elif g.shape != self.shape:
            raise ValueError(f"slice of shape {g.shape}, expected {self.shape}")
        h, w = g.shape
        f = min(1.0, float(self.max_size) / max(h, w))
        lin = _resize(np.maximum(g, 0), f)
        if self.norm is None:
            self.norm = float(np.mean(lin)) or 1.0
        cur = _prepare(lin / np.float32(self.norm), **self.opts)
        prev, self.prev = self.prev, cur
        if prev is None:
            return None, None
        sh, sw = cur.rep.shape
        try:
            m, info = _coarse_pair(prev, cur, model=self.model)
            check = info["phase_shift"] if (info.get("phase_response") or 0) >= _MIN_PHASE_RESPONSE else None
            m, lk = _fine_pair(prev, cur, m, model=self.model, equalise=self.equalise, window=_WINDOW,
                               iterations=self.iterations, robust=self.robust, check=check)
            info["cc"] = lk["cc"]
        except (cv2.error, ValueError, np.linalg.LinAlgError) as err:
            d, resp = _phase_shift(prev.phase, cur.phase)
            d = d / np.array([prev.phase.shape[1] / sw, prev.phase.shape[0] / sh])
            info = {"method": "phase", "cc": None, "phase_shift": d, "phase_response": resp,
                    "note": f"registration failed ({_short(err)}); phase-correlation shift used"}
            m = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]])
            if resp < _MIN_PHASE_RESPONSE:
                m = np.eye(2, 3)
                info["note"] += f"; phase correlation inconclusive (response {resp:.3f}), identity used"
        self.count += 1
        if self.still_px is not None:
            if self.test is None:
                self.test = ChainTest(sw / w, self.still_px)
            info["moving"] = self.test.push(prev, cur, m, self.count)
        if (sh, sw) != (h, w):
            m = _rescale(m, w / sw, h / sh)
        return np.asarray(m, np.float64), info

    @property
    def moving(self) -> bool:
        """Whether the slices pushed so far move (True when no test was asked for)."""
        return self.test.moving if self.test is not None else self.still_px is None

    @property
    def reason(self) -> str | None:
        """Why the stack is taken as moving or still (None without the test)."""
        return None if self.test is None else self.test.reason
