"""After every change, off the event loop: the live registration while sampling, then the guidance.

**Live registration.** While ``StartSurfaceSampling`` runs and a landmark registration exists, every new surface
point starts a registration of all the points so far (the same fit, inputs and quality gates as RegisterSurface:
``surface_fit_inputs``), in a worker thread, one at a time and at most ``guidance.live_max_rate_hz`` a second;
points that arrive during a fit are taken by the next one. A fit that passes the quality gates becomes the live
registration: published at once as ``ReferenceToRas`` with ``Live=1``, ``ExpectedTRE`` (worst over the guidance
targets) and ``PointCount``. A fit that fails them is withheld (never sent) and counted, with its reason, in
GetStatus. The live registration is not journaled and never becomes the registration of record: that is still
``RegisterSurface`` (``Live=0``), which drops the live one, as do a new landmark registration, deleted points, a
new model or plan, and Reset.

**The goal.** With ``registration.target_tre_mm`` set, a live registration whose expected TRE is at or below it is
announced (log, GetStatus ``TargetReached=1``, the report's guidance block, the panel) and, with
``registration.stop_sampling_at_target``, sampling stops by itself.

**Guidance** is recomputed after every change (less often while sampling, below) on the live registration when
there is one, else on the registration of record (workflow.guidance); it uses the live fit's own rows
(``SurfaceResult.design``). Live fits and guidance computations run one at a time (side by side they would only
contend for the interpreter), so a live fit waits at most for one guidance computation. While sampling, the live
fits come first: a guidance computation on many points takes several live fits' time, so there it runs at most once
a second and only once no new point has come for as long as the last one took (the stylus paused, or points come
slower than it computes); a point that arrives during one waits for it. Painting faster than that (a new point
every tracker frame) leaves the guidance as it was until the stylus pauses.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from registration_service.workflow.collecting import CollectionSteps
from registration_service.workflow.common import CommandFailed, Outcome, fmt
from registration_service.workflow.guidance import GuidanceSteps
from registration_service.workflow.suggestions import (
    GuidanceView,
    effective_noise,
    run_guidance_job,
    weight_noise,
)

logger = logging.getLogger(__name__)

GUIDANCE_INTERVAL_WHILE_SAMPLING_S = 1.0

LiveListener = Callable[[], None]


@dataclass(frozen=True, eq=False)
class LiveFit:
    """A live registration that passed the quality gates."""

    matrix: np.ndarray
    expected_tre_mm: float  # worst over the guidance targets
    expected_tre_centre_mm: float
    point_count: int
    rms_mm: float
    fre_mm: float
    fit_ms: float
    points_key: tuple[Any, ...]
    basis: dict[str, Any]  # what the guidance needs of it (workflow.guidance._design_basis)


@dataclass
class LiveStats:
    fits: int = 0
    withheld: int = 0
    withheld_reason: str = ""
    stopped_at_target: bool = False


def _live_registration(inputs: Any, initial: np.ndarray, targets: np.ndarray) -> tuple[Any, float, float]:
    """register_surface on the sampling's points (a worker thread) and its expected TRE worst over ``targets``."""
    from registration_service.algorithms import register_surface, tre_from_covariance

    started = time.perf_counter()
    result = register_surface(
        inputs.model,
        inputs.surface,
        inputs.measured,
        inputs.planned,
        initial=initial,
        noise=inputs.noise,
        max_iterations=inputs.max_iterations,
        **inputs.options,
    )
    worst = float(tre_from_covariance(result.covariance, inputs.model.centroid, targets).max())
    return result, worst, (time.perf_counter() - started) * 1e3


class LiveSteps(GuidanceSteps, CollectionSteps):
    """Live registration while sampling, the goal, and the after-every-change refresh of the guidance."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._live: LiveFit | None = None
        self._live_stats = LiveStats()
        self._live_listeners: list[LiveListener] = []
        self._refresh_task: asyncio.Task[None] | None = None
        self._refresh_wanted = False
        self._guidance_task: asyncio.Task[None] | None = None
        self._guidance_wanted = False
        self._refresh_timer: asyncio.TimerHandle | None = None
        # One computation at a time, live fit or guidance: run side by side they only contend for the GIL (small
        # array operations hold it), and a live fit then takes many times its own time.
        self._computing = asyncio.Lock()
        self._last_live_start = -1e9
        self._last_guidance = -1e9
        self._guidance_seconds = 0.0  # how long the last guidance computation took
        self._last_point_at = -1e9  # when the newest surface point came in
        self._last_point_id = 0
        self._record_key: tuple[Any, ...] = ()
        self.add_outputs_listener(self._state_changed)

    # -- views -----------------------------------------------------------------------------------
    def live_fit(self) -> LiveFit | None:
        """The live registration clients are shown (None when the registration of record is)."""
        return self._live

    def add_live_listener(self, listener: LiveListener) -> None:
        """Called (on the event loop) when a new live registration is ready to publish."""
        self._live_listeners.append(listener)

    def live_status(self) -> dict[str, str]:
        live, stats = self._live, self._live_stats
        metadata = {
            "Live": "1" if live is not None else "0",
            "LiveFits": str(stats.fits),
            "LiveWithheld": str(stats.withheld),
        }
        if live is not None:
            metadata.update(
                {
                    "LivePointCount": str(live.point_count),
                    "LiveExpectedTRE": fmt(live.expected_tre_mm),
                    "LiveFitMs": f"{live.fit_ms:.1f}",
                }
            )
        if stats.withheld_reason:
            metadata["LiveWithheldReason"] = stats.withheld_reason
        if stats.stopped_at_target:
            metadata["SamplingStoppedAtTarget"] = "1"
        return metadata

    def guidance_summary(self) -> dict[str, Any]:
        block = super().guidance_summary()
        live, stats = self._live, self._live_stats
        block["live"] = {
            "active": live is not None,
            "point_count": None if live is None else live.point_count,
            "expected_tre_mm": None if live is None else live.expected_tre_mm,
            "fits": stats.fits,
            "withheld": stats.withheld,
            "withheld_reason": stats.withheld_reason or None,
            "stopped_at_target": stats.stopped_at_target,
        }
        return block

    # -- sampling ------------------------------------------------------------------------------------
    def start_surface_sampling(self, min_distance_mm: float | None) -> Outcome:
        outcome = super().start_surface_sampling(min_distance_mm)
        self._live_stats = LiveStats()
        self._request_refresh()
        rate = self.config.guidance.live_max_rate_hz
        goal = self.config.registration.target_tre_mm
        text = outcome.message + f"; live registration as points arrive (at most {rate:g} a second)"
        if goal is not None:
            stop = " and stops there" if self.config.registration.stop_sampling_at_target else ""
            text += f"; goal: expected TRE {goal:g} mm{stop}"
        return Outcome(text, outcome.metadata)

    def stop_surface_sampling(self) -> Outcome:
        stats = self._live_stats
        if self._sampling_min_distance is None and stats.stopped_at_target:
            outcome = Outcome(
                f"surface sampling had stopped by itself at the goal: {len(self.state.surface)} surface points",
                {"SurfacePoints": str(len(self.state.surface))},
            )
        else:
            outcome = super().stop_surface_sampling()
        self._request_refresh()
        metadata = {**outcome.metadata, "LiveFits": str(stats.fits), "LiveWithheld": str(stats.withheld)}
        text = outcome.message + f"; live registrations: {stats.fits}, {stats.withheld} withheld"
        live = self._live
        if live is not None:
            metadata["ExpectedTRE"] = fmt(live.expected_tre_mm)
            metadata["PointCount"] = str(live.point_count)
            metadata.update(self._goal_metadata(live.expected_tre_mm))
            text += (
                f"; the last: {live.point_count} points, expected TRE {live.expected_tre_mm:.2f} mm worst over "
                f"{self._targets_text_now()}{self._goal_text(live.expected_tre_mm)}; RegisterSurface makes it the "
                "registration of record"
            )
        return Outcome(text, metadata)

    # -- after every change ------------------------------------------------------------------------------
    def _points_key(self) -> tuple[Any, ...]:
        state = self.state
        last = state.surface[-1] if state.surface else None
        return (
            state.session_id,
            len(state.surface),
            id(last),
            tuple(sorted(state.landmarks)),
            id(state.landmark_result),
        )

    def _state_changed(self) -> None:
        if self.session is None:
            return
        state = self.state
        newest = id(state.surface[-1]) if state.surface else 0
        if newest != self._last_point_id:
            self._last_point_id, self._last_point_at = newest, self.clock()
        record = (
            state.session_id,
            id(state.landmark_result),
            id(state.surface_result),
            id(state.model),
            id(state.planned),
        )
        live = self._live
        if live is not None:
            count = live.point_count
            kept = (
                record == self._record_key
                and len(state.surface) >= count
                and live.points_key[0] == state.session_id
                and live.points_key[3] == tuple(sorted(state.landmarks))
                and id(state.surface[count - 1]) == live.points_key[2]
            )
            if not kept:
                self._live = None
        self._record_key = record
        self._request_refresh()

    def _guidance_key(self) -> tuple[Any, ...]:
        live = self._live
        return (*super()._guidance_key(), None if live is None else id(live))

    def _design_basis(self) -> dict[str, Any]:
        live = self._live
        if live is not None and live.points_key == self._points_key():
            return dict(live.basis)
        return super()._design_basis()

    def _request_refresh(self) -> None:
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no event loop (a synchronous caller): SuggestPoint computes on demand
            return
        self._refresh_wanted = True
        if self._refresh_task is None or self._refresh_task.done():
            self._refresh_task = loop.create_task(self._refresh_loop())

    async def _refresh_loop(self) -> None:
        """Live registrations, one at a time and at a bounded rate; each change also asks for new guidance, which
        runs as its own task so that a live registration never waits behind it."""
        try:
            while self._refresh_wanted and self.session is not None:
                self._refresh_wanted = False
                if self._live_wanted():
                    wait = self._last_live_start + 1.0 / self.config.guidance.live_max_rate_hz - self.clock()
                    if wait > 0:
                        await asyncio.sleep(wait)
                    self._last_live_start = self.clock()
                    await self._live_registration()
                self._request_guidance()
        except Exception:
            logger.exception("live registration failed")

    def _request_guidance(self) -> None:
        self._guidance_wanted = True
        if self._guidance_task is None or self._guidance_task.done():
            self._guidance_task = asyncio.get_running_loop().create_task(self._guidance_loop())

    async def _guidance_loop(self) -> None:
        try:
            while self._guidance_wanted and self.session is not None:
                self._guidance_wanted = False
                await self._refresh_guidance()
        except Exception:
            logger.exception("guidance refresh failed")

    def _live_wanted(self) -> bool:
        state = self.state
        if self._sampling_min_distance is None or len(state.surface) < 3:
            return False
        landmark = state.landmark_result
        if landmark is None or landmark.get("status") != "ok":
            return False
        return self._live is None or self._live.points_key != self._points_key()

    async def _live_registration(self) -> None:
        try:
            inputs = self.surface_fit_inputs(None, {})
        except CommandFailed as exc:
            logger.debug("no live registration: %s", exc)
            return
        key = self._points_key()
        record = self._record_key
        previous = self._live
        initial = (
            previous.matrix if previous is not None and previous.points_key[3] == key[3] else inputs.initial
        )
        targets, _ = self._targets_now(inputs.model)
        try:
            async with self._computing:
                result, worst, fit_ms = await asyncio.to_thread(_live_registration, inputs, initial, targets)
        except (ValueError, np.linalg.LinAlgError) as exc:  # RegistrationInputError is a ValueError
            self._withhold(f"refused: {exc}")
            return
        if self.session is None or record != self._record_key or key[0] != self.state.session_id:
            return  # a registration of record, a reset or new inputs came in meanwhile
        count = inputs.surface.shape[0]
        state = self.state
        if len(state.surface) < count or id(state.surface[count - 1]) != key[2]:
            return  # points deleted meanwhile
        self._live_stats.fits += 1
        if result.status != "ok":
            self._withhold("; ".join(result.warnings) or "failed the quality gates")
            return
        basis = {
            "pose": np.asarray(result.matrix, dtype=float),
            "noise": effective_noise(result.noise, inputs.noise),
            "weight_noise": weight_noise(result.noise, inputs.noise),
            "outliers": tuple(int(i) for i in result.outlier_indices),
            "on_surface": tuple(bool(f) for f in result.landmarks_on_surface)
            if result.landmarks_on_surface
            else bool(inputs.options.get("landmarks_on_surface", True)),
            "name": "live registration",
            "design": result.design,  # the fit's own rows: the guidance adds its candidates to them
        }
        self._live = LiveFit(
            matrix=np.asarray(result.matrix, dtype=float),
            expected_tre_mm=worst,
            expected_tre_centre_mm=float(result.expected_tre_mm),
            point_count=count,
            rms_mm=float(result.surface_distance_mm["rms"]),
            fre_mm=float(result.fre_rms_mm),
            fit_ms=fit_ms,
            points_key=key,
            basis=basis,
        )
        for listener in list(self._live_listeners):
            try:
                listener()
            except Exception:
                logger.exception("live listener failed")
        self._check_goal(worst)

    def _withhold(self, reason: str) -> None:
        self._live_stats.withheld += 1
        self._live_stats.withheld_reason = reason
        logger.info("live registration withheld: %s", reason)

    def _check_goal(self, expected: float) -> None:
        goal = self.config.registration.target_tre_mm
        if goal is None or expected > goal or self._sampling_min_distance is None:
            return
        if self.config.registration.stop_sampling_at_target:
            self._sampling_min_distance = None
            self._live_stats.stopped_at_target = True
            logger.info(
                "goal reached: expected TRE %.2f mm <= %g mm (registration.target_tre_mm); surface sampling stopped",
                expected,
                goal,
            )
            self._outputs_changed()
        else:
            logger.info(
                "goal reached: expected TRE %.2f mm <= %g mm (registration.target_tre_mm)", expected, goal
            )

    async def _refresh_guidance(self) -> None:
        now = self.clock()
        if self._sampling_min_distance is not None:
            wait = max(
                self._last_guidance + GUIDANCE_INTERVAL_WHILE_SAMPLING_S - now,
                self._last_point_at + self._guidance_seconds - now,
            )
            if wait > 0:
                self._refresh_later(wait)
                return
        try:
            job = self._guidance_job(self.config.guidance.published_count)
        except CommandFailed as exc:
            view = self._guidance_view
            if view is None or view.problem != str(exc):
                self._store_guidance(GuidanceView(self._guidance_key(), problem=str(exc)))
            return
        view = self._guidance_view
        if view is not None and view.key == job.key:
            return
        self._last_guidance = now
        async with self._computing:
            started = self.clock()
            result = await asyncio.to_thread(run_guidance_job, job, self._guidance_regions)
            self._guidance_seconds = self.clock() - started
        if self.session is None or result.key != self._guidance_key():
            self._guidance_wanted = True  # the state moved on meanwhile: again
            return
        self._store_guidance(result)

    def _refresh_later(self, delay: float) -> None:
        if self._refresh_timer is not None and not self._refresh_timer.cancelled():
            return
        loop = asyncio.get_running_loop()

        def again() -> None:
            self._refresh_timer = None
            self._request_guidance()

        self._refresh_timer = loop.call_later(delay, again)
