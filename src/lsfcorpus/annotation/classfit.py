"""One class model's EM fits, its seeds and its fallback sizes, as an object that advances.

:func:`lsfcorpus.annotation.train.train_class_model` trains every seed of a size to the end
and keeps the best acceptable one, walking :func:`~lsfcorpus.annotation.train.size_ladder`
when a size is infeasible or every seed fails. :class:`ClassFit` does the same with the
fits held as :class:`~lsfcorpus.annotation.emfit.EMRun`: a caller can advance every seed a
few iterations, compare them (:meth:`ClassFit.prune` keeps the leaders), score the current
models (:meth:`ClassFit.current_model`) and finish only what is worth finishing
(:meth:`ClassFit.finish`). Finishing a run that was advanced in steps gives the iterations
one uninterrupted run gives.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from lsfcorpus.annotation.emfit import EMRun, initial_parameters
from lsfcorpus.annotation.gmmhmm import FastGMMHMM

#: What a finished EM run gives: ``(model, history, status, message, log messages)``.
RunResult = tuple[FastGMMHMM, list[float], str, str, list[str]]


def _finished(run: EMRun) -> RunResult:
    """The result of a run advanced to its end (one seam, for tests)."""
    run.advance()
    return run.result()


class ClassFit:
    """The EM fits of one class model: every seed of the first feasible size of the ladder.

    Parameters
    ----------
    X : (n_frames, n_features) float
        Training frames, sequences concatenated.
    lengths : (n_sequences,) int
    ladder : sequence of (n_states, n_mix)
        Sizes in the order they are tried (the requested size first).
    seeds : sequence of int
    n_iter, tol, covariance_type, covar_floor
        As :func:`~lsfcorpus.annotation.emfit.fit_gmmhmm`.
    min_frames_per_component : float
        A size needs at least this many frames per state and component.
    label : str
        For messages (``"class 'joy'"``).
    init_cache : dict, optional
        k-means results shared with other fits on the same frames
        (:func:`~lsfcorpus.annotation.emfit.initial_parameters`' ``cache``).
    start : bool
        Start the first feasible size now (else :meth:`start` does).
    """

    def __init__(
        self,
        X: np.ndarray,
        lengths: np.ndarray,
        *,
        ladder: Sequence[tuple[int, int]],
        seeds: Sequence[int],
        n_iter: int,
        tol: float,
        covariance_type: str,
        covar_floor: Any,
        min_frames_per_component: float,
        label: str,
        init_cache: dict | None = None,
        start: bool = True,
    ) -> None:
        self.X, self.lengths = X, lengths
        self.ladder = [(int(s), int(m)) for s, m in ladder]
        self.seeds = [int(s) for s in seeds]
        self.fit_args = {"n_iter": n_iter, "tol": tol, "covariance_type": covariance_type,
                         "covar_floor": covar_floor}
        self.min_frames_per_component = float(min_frames_per_component)
        self.label = label
        self.init_cache = init_cache
        self.reasons: list[str] = []
        self.notes: list[str] = []
        self.attempts: list[dict[str, Any]] = []
        self.runs: list[tuple[int, EMRun]] = []
        self.size: tuple[int, int] | None = None
        self._next = 0
        if start:
            self.start()

    def __getstate__(self) -> dict:
        """Picklable without the k-means cache (shared by the fits of one process; a size
        started without it gets the same starting points)."""
        state = dict(self.__dict__)
        state["init_cache"] = None
        return state

    def start(self) -> None:
        """Start the first feasible size of the ladder (done at construction unless
        ``start=False``)."""
        self._start_next_size()

    def _start_next_size(self) -> bool:
        """Start every seed of the next feasible size of the ladder; False when none is left."""
        n = self.X.shape[0]
        floor = np.asarray(self.fit_args["covar_floor"], dtype=float)
        while self._next < len(self.ladder):
            s, m = self.ladder[self._next]
            self._next += 1
            if n < self.min_frames_per_component * s * m:
                self.reasons.append(f"{s}x{m}: {n} frames < {self.min_frames_per_component:g} "
                                    f"x {s} x {m}")
                continue
            self.size = (s, m)
            ct = self.fit_args["covariance_type"]
            self.runs = [(seed, EMRun(self.X, self.lengths, n_states=s, n_mix=m, seed=seed,
                                      init=initial_parameters(self.X, self.lengths, s, m, ct,
                                                              seed, floor,
                                                              cache=self.init_cache),
                                      **self.fit_args))
                         for seed in self.seeds]
            return True
        self.size, self.runs = None, []
        return False

    def advance(self, n: int | None = None) -> None:
        """Advance every live run by up to ``n`` EM iterations (None: to its end)."""
        for _, run in self.runs:
            run.advance(n)

    def release(self) -> None:
        """Drop every live run's kept frame products (:meth:`EMRun.release`)."""
        for _, run in self.runs:
            run.release()

    def _objective(self, run: EMRun) -> float:
        h = run.history
        return h[-1] if h and np.isfinite(h[-1]) else -np.inf

    def prune(self, keep: int = 1) -> None:
        """Keep the ``keep`` runs with the best objective so far; the others are recorded in
        ``attempts`` with status ``"pruned"``."""
        if len(self.runs) <= keep:
            return
        order = sorted(range(len(self.runs)), key=lambda i: -self._objective(self.runs[i][1]))
        for i in order[keep:]:
            seed, run = self.runs[i]
            s, m = self.size
            self.attempts.append({"n_states": s, "n_mix": m, "seed": seed,
                                  "log_likelihood": self._objective(run), "status": "pruned",
                                  "n_iter": len(run.history)})
        self.runs = [self.runs[i] for i in sorted(order[:keep])]

    def current_model(self) -> FastGMMHMM | None:
        """The model of the run with the best objective so far (its parameters after its
        last M-step), or None before any iteration or size."""
        if not self.runs:
            return None
        return max(self.runs, key=lambda r: self._objective(r[1]))[1].model

    def finish(self) -> tuple[dict[str, Any] | None, str | None]:
        """Run every live run to its end and keep the best acceptable one; when every seed of
        the size fails, start the next size of the ladder and finish that.

        Returns
        -------
        best : dict or None
            ``model, history, status, message, ll, seed, logs`` of the kept run; None when no
            size of the ladder trains (``reasons`` says why).
        fallback : str or None
            The fallback taken, when the kept size is not the requested one.
        """
        while self.size is not None:
            s, m = self.size
            best: dict[str, Any] | None = None
            for seed, run in self.runs:
                model, history, status, message, logs = _finished(run)
                ll = history[-1] if history else float("nan")
                self.attempts.append({"n_states": s, "n_mix": m, "seed": seed,
                                      "log_likelihood": ll, "status": status,
                                      "n_iter": len(history)})
                if status not in ("converged", "max_iter"):
                    self.notes.append(f"{self.label}: {s} states x {m} components, seed "
                                      f"{seed}: {message}; seed rejected")
                    continue
                if best is None or ll > best["ll"]:
                    best = {"model": model, "history": history, "status": status,
                            "message": message, "ll": ll, "seed": seed, "logs": logs}
            if best is not None:
                fb = None
                if (s, m) != self.ladder[0]:
                    n_states, n_mix = self.ladder[0]
                    fb = (f"{n_states} states x {n_mix} components -> {s} x {m} "
                          f"({'; '.join(self.reasons)})")
                    self.notes.append(f"{self.label}: fallback {fb}")
                self.runs = []
                return best, fb
            self.reasons.append(f"{s}x{m}: every seed failed")
            self._start_next_size()
        return None, None
