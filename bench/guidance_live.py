"""Live registration through the real processes: vicra-sim (TCP, at the tracker's frame rate), tracker-server,
registration-service, and an OpenIGTLink client of each (this process).

After the landmark registration, ``StartSurfaceSampling`` runs while the simulated stylus is moved from point to
point of the bundled femur's bone (a jump every ``PERIOD_S``, farther than the sampling's spacing, so each jump is one
new surface point). For every point the client notes when the first tracker frame at the new place reached it
(StylusTipToReference from tracker-server) and when registration-service's ``ReferenceToRas`` with ``Live=1`` and
the new ``PointCount`` reached it: the latency from a new sample to the updated registration at a client, through
both services and the journal's fsync. Also: the services' CPU while painting (from /proc), how many live fits were
withheld (GetStatus), the live update rate when points come faster than the rate bound, and the rate of the live
``StylusTipToRas`` during painting against the tracker's frame rate (the event loop and the tracker subscription
are not starved by the fits). Painting at 20 Hz (the Vicra) and at 60 Hz.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import subprocess
import sys
import tempfile
import threading
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from bench.registration_sim import farthest_points
from navdemo.compose import free_local_port, stop_process
from navdemo.simcontrol import SimControl
from protocols.igtl.client import IgtlClient
from protocols.igtl.codec import Message, TransformBody
from protocols.igtl.commands import build_command_message, parse_command_reply
from registration_service.config import BUNDLED_FEMUR
from registration_service.io.mesh import load_mesh
from registration_service.io.points import write_markups_json

ROOT = Path(__file__).resolve().parent.parent
RATES_HZ = (20, 60)
POINTS = 40
PERIOD_S = 0.25  # a new surface point every 0.25 s (4 a second: painting at ~15-20 mm/s with 4 mm spacing)
FAST_POINTS = 30
FAST_PERIOD_S = 0.04  # 25 points a second
MIN_DISTANCE_MM = 4.0
TIMEOUT_S = 3.0
# Painting at the tracker's rate: a new place every tracker frame for PAINT_S, on a fresh set of surface points
# (MinDistanceMm PAINT_MIN_DISTANCE_MM), the places a walk over well-spread vertices of the bone.
PAINT_S = 4.0
PAINT_MIN_DISTANCE_MM = 3.0
PAINT_RUNS = 3  # each on a fresh set of points: a shared machine's pauses move one run's tail by tens of ms


def _env() -> dict[str, str]:
    path = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": str(ROOT) + (os.pathsep + path if path else "")}


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Clients:
    """Two OpenIGTLink clients on one event loop in a thread: of tracker-server and of registration-service."""

    def __init__(self, tracker_port: int, service_port: int) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.lock = threading.Lock()
        self.frames: list[tuple[float, np.ndarray]] = []  # StylusTipToReference tip positions
        self.live: list[tuple[float, int]] = []  # ReferenceToRas Live=1: (arrival, PointCount)
        self.tips: list[float] = []  # StylusTipToRas arrivals
        self.next_id = 0

        def from_tracker(msg: Message) -> None:
            if isinstance(msg.body, TransformBody) and msg.device_name == "StylusTipToReference":
                with self.lock:
                    self.frames.append((time.monotonic(), np.asarray(msg.body.matrix)[:3, 3].copy()))

        def from_service(msg: Message) -> None:
            now = time.monotonic()
            if msg.type != "TRANSFORM":
                return
            with self.lock:
                if msg.device_name == "ReferenceToRas" and msg.metadata.get("Live") == "1":
                    self.live.append((now, int(msg.metadata["PointCount"])))
                elif msg.device_name == "StylusTipToRas":
                    self.tips.append(now)

        async def start() -> tuple[IgtlClient, IgtlClient]:
            tracker = IgtlClient("127.0.0.1", tracker_port, on_message=from_tracker, backoff_max=0.3)
            service = IgtlClient("127.0.0.1", service_port, on_message=from_service, backoff_max=0.3)
            for client in (tracker, service):
                await client.start()
                await client.wait_connected(20)
            return tracker, service

        self.tracker, self.service = asyncio.run_coroutine_threadsafe(start(), self.loop).result(30)

    def command(self, name: str, **attributes: object) -> tuple[bool, str, dict[str, str]]:
        self.next_id += 1
        msg = build_command_message(name, {k: str(v) for k, v in attributes.items()}, self.next_id)
        reply = asyncio.run_coroutine_threadsafe(self.service.request(msg, 20), self.loop).result(25)
        _, result = parse_command_reply(reply)
        return result.ok, result.message, dict(result.metadata)

    def check(self, name: str, **attributes: object) -> dict[str, str]:
        ok, message, metadata = self.command(name, **attributes)
        if not ok:
            raise RuntimeError(f"{name} failed: {message}")
        return metadata

    def close(self) -> None:
        async def stop() -> None:
            await self.tracker.close()
            await self.service.close()

        asyncio.run_coroutine_threadsafe(stop(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


def start_processes(work: Path, rate_hz: int) -> tuple[list[subprocess.Popen[Any]], SimControl, int, int]:
    sim = subprocess.Popen(
        [sys.executable, "-m", "vicra_sim.cli", "--tcp", "127.0.0.1:0", "--control", "127.0.0.1:0"]
        + ["--rate-hz", str(rate_hz), "--seed", "7"],
        stdout=subprocess.PIPE,
        stderr=open(work / "vicra-sim.log", "w"),  # noqa: SIM115 - closed with the process
        stdin=subprocess.DEVNULL,
        text=True,
        env=_env(),
    )
    assert sim.stdout is not None
    link = sim.stdout.readline().strip()
    control = sim.stdout.readline().split()[-1]
    config = yaml.safe_load((ROOT / "configs" / "sim.yaml").read_text())
    config["device"]["rate_hz"] = rate_hz
    for tool in config["tools"]:
        tool["rom_file"] = str(ROOT / "configs" / tool["rom_file"])
    (work / "tracker.yaml").write_text(yaml.safe_dump(config))
    tracker_port, service_port = free_local_port(), free_local_port()
    tracker = subprocess.Popen(
        [sys.executable, "-m", "tracker_server.cli", "--config", str(work / "tracker.yaml")]
        + ["--device", f"socket://{link}", "--port", str(tracker_port)],
        stdout=subprocess.DEVNULL,
        stderr=open(work / "tracker-server.log", "w"),  # noqa: SIM115
        stdin=subprocess.DEVNULL,
        env=_env(),
    )
    service = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "registration_service.cli",
            "--config",
            str(ROOT / "configs" / "registration.yaml"),
        ]
        + ["--tracker", f"127.0.0.1:{tracker_port}", "--port", str(service_port)]
        + ["--session-dir", str(work / "sessions"), "--panel", "127.0.0.1:0", "--file-dir", str(work)],
        stdout=subprocess.PIPE,
        stderr=open(work / "registration-service.log", "w"),  # noqa: SIM115
        stdin=subprocess.DEVNULL,
        text=True,
        env=_env(),
    )
    assert service.stdout is not None
    service.stdout.readline()  # "registration-service listening on ..."
    host, _, port = control.rpartition(":")
    return [sim, tracker, service], SimControl(host, int(port)), tracker_port, service_port


def stop_processes(procs: list[subprocess.Popen[Any]]) -> None:
    for proc in reversed(procs):
        stop_process(proc, timeout_s=10)


def _wait(predicate: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return False


def _first_frame_moved(
    clients: Clients, seen: int, previous: np.ndarray | None, apart_mm: float = MIN_DISTANCE_MM / 2
) -> float | None:
    """Arrival of the first tracker frame after index ``seen`` whose tip left ``previous`` (by ``apart_mm``)."""
    with clients.lock:
        for arrival, tip in clients.frames[seen:]:
            if previous is None or np.linalg.norm(tip - previous) > apart_mm:
                return arrival
    return None


def _live_arrival(clients: Clients, count: int) -> float | None:
    """Arrival of the first live ReferenceToRas with at least ``count`` points."""
    with clients.lock:
        return next((t for t, c in clients.live if c >= count), None)


def _round_trip_ms(clients: Clients, fit_ms: list[float] | None = None) -> float:
    """A GetStatus round trip (ms); with ``fit_ms``, the live fit's own time it reports is kept."""
    started = time.monotonic()
    status = clients.check("GetStatus")
    took = (time.monotonic() - started) * 1e3
    if fit_ms is not None and "LiveFitMs" in status:
        fit_ms.append(float(status["LiveFitMs"]))
    return took


def _paint(
    clients: Clients,
    sim: SimControl,
    path: np.ndarray,
    period: float,
    first_count: int,
    round_trips: list[float] | None = None,
    fit_ms: list[float] | None = None,
) -> list[float | None]:
    """Touch each point of ``path``; the latency of each new point's live registration (None: none came). With
    ``round_trips``, a GetStatus round trip after each point (the event loop answering while it fits)."""
    latencies: list[float | None] = []
    for k, point in enumerate(path):
        started = time.monotonic()
        with clients.lock:
            previous = clients.frames[-1][1] if clients.frames else None
            seen = len(clients.frames)
        sim.place_tip(point)
        count = first_count + k + 1
        arrived = None
        if _wait(lambda s=seen, p=previous: _first_frame_moved(clients, s, p) is not None, TIMEOUT_S):
            arrived = _first_frame_moved(clients, seen, previous)
        patience = TIMEOUT_S if period > 0.1 else period * 3
        if (
            count >= 3
            and arrived is not None
            and _wait(lambda c=count: _live_arrival(clients, c) is not None, patience)
        ):
            when = _live_arrival(clients, count)
            assert when is not None
            latencies.append((when - arrived) * 1e3)
        elif count >= 3:
            latencies.append(None)
        if round_trips is not None:
            round_trips.append(_round_trip_ms(clients, fit_ms))
        rest = period - (time.monotonic() - started)
        if rest > 0:
            time.sleep(rest)
    return latencies


def register_landmarks(clients: Clients, sim: SimControl, bone: np.ndarray, work: Path) -> None:
    """Once the stylus is seen: four planned landmarks spread over the bone, each touched and collected (retried
    while the still window is not full yet, as navdemo does), then RegisterLandmarks."""
    if not _wait(lambda: clients.command("GetStatus")[2].get("PointerValid") == "1", 30):
        raise RuntimeError("the stylus never became valid")
    planned = bone[farthest_points(bone, 4, 0)]
    plan = work / "plan.mrk.json"
    write_markups_json(plan, [f"L-{i + 1}" for i in range(4)], planned, name="PlannedLandmarks")
    clients.check("SetPlannedLandmarks", File=plan)
    for i, point in enumerate(planned, start=1):
        sim.place_tip(point)
        for _ in range(10):
            if clients.command("CollectLandmark", Index=i)[0]:
                break
            time.sleep(0.3)
        else:
            clients.check("CollectLandmark", Index=i)
    clients.check("RegisterLandmarks")


def painting_path(bone: np.ndarray, count: int) -> np.ndarray:
    """``count`` well-spread vertices of the bone (below its cut cap), ordered as a walk: each the nearest of the
    rest to the one before, so the stylus paints rather than jumps."""
    below = bone[bone[:, 2] < bone[:, 2].max() - 5.0]
    spread = below[farthest_points(below, count, 0)]
    order = [0]
    left = set(range(1, count))
    while left:
        rest = np.fromiter(left, dtype=int)
        nearest = int(rest[np.argmin(np.linalg.norm(spread[rest] - spread[order[-1]], axis=1))])
        order.append(nearest)
        left.remove(nearest)
    return spread[order]


def paint_at_frame_rate(
    clients: Clients, sim: SimControl, path: np.ndarray, rate_hz: int, pid: int
) -> dict[str, Any]:
    """Place the tip at the next point of ``path`` once per tracker frame (the next as soon as a frame has shown
    the last, so that no place is skipped between two frames); afterwards match every new place the tracker
    reported (StylusTipToReference moved) to the live ReferenceToRas with that PointCount."""
    status = clients.check("GetStatus")
    first_count = int(status["SurfacePoints"])
    with clients.lock:
        seen, live0 = len(clients.frames), len(clients.live)
    cpu0, wall0 = _cpu_seconds(pid), time.monotonic()
    period = 1.0 / rate_hz
    for point in path:
        with clients.lock:
            shown, before = len(clients.frames), clients.frames[-1][1]
        sim.place_tip(point)
        # the next place once a frame has shown this one (an arrival time); a frame lost on the way: after three
        _wait(partial(_first_frame_moved, clients, shown, before, PAINT_MIN_DISTANCE_MM / 2), 3 * period)
    wall = time.monotonic() - wall0
    cpu = 100.0 * (_cpu_seconds(pid) - cpu0) / wall
    time.sleep(0.5)  # the last fits
    status = clients.check("GetStatus")
    collected = int(status["SurfacePoints"]) - first_count
    with clients.lock:
        frames = clients.frames[seen:]
        live = clients.live[live0:]
        # the tip before painting began: the first frame after ``seen`` may already show the first new place
        previous = clients.frames[seen - 1][1] if seen else None
    places: list[float] = []  # arrival of the first frame at each new place
    for arrival, tip in frames:
        if previous is not None and np.linalg.norm(tip - previous) > PAINT_MIN_DISTANCE_MM / 2:
            places.append(arrival)
        previous = tip
    counts = sorted({count for _, count in live if count > first_count})
    latencies = []
    for index, arrival in enumerate(places):
        count = first_count + index + 1
        if count < 3:
            continue  # no live fit of its own (a fit needs three points): the next place's fit would be timed
        when = next((t for t, c in live if c >= count), None)
        if when is not None:
            latencies.append((when - arrival) * 1e3)
    frame_rate = (len(frames) - 1) / (frames[-1][0] - frames[0][0]) if len(frames) > 1 else 0.0
    return {
        "first_count": first_count,
        "last_count": max((count for _, count in live), default=first_count),
        "placed": len(path),
        "places": len(places),
        "collected": collected,
        # a live fit needs three surface points: the samples that bring the count to three or more
        "fittable": first_count + collected - max(first_count, 2),
        "fits_published": len(counts),
        "samples_per_s": collected / wall,
        "fits_per_s": len(counts) / wall,
        "frame_rate": frame_rate,
        "latency_ms": latencies,
        "cpu": cpu,
        "withheld": int(status.get("LiveWithheld", "0")),
    }


def measure_rate(rate_hz: int) -> dict[str, Any]:
    bone = np.asarray(load_mesh(BUNDLED_FEMUR).vertices, dtype=float)
    with tempfile.TemporaryDirectory(prefix="navreg-live-") as tmp:
        work = Path(tmp)
        procs, sim, tracker_port, service_port = start_processes(work, rate_hz)
        clients: Clients | None = None
        try:
            clients = Clients(tracker_port, service_port)
            register_landmarks(clients, sim, bone, work)
            patch = bone[np.linalg.norm(bone - bone[700], axis=1) < 45.0]
            path = patch[farthest_points(patch, POINTS + FAST_POINTS, 0)]
            sim.place_tip(path[0])
            time.sleep(0.5)
            with clients.lock:
                tips_idle0 = len(clients.tips)
            idle0 = time.monotonic()
            idle_trips = [_round_trip_ms(clients) for _ in range(10)]
            time.sleep(max(0.0, 2.0 - (time.monotonic() - idle0)))
            with clients.lock:
                idle_tip_rate = (len(clients.tips) - tips_idle0) / (time.monotonic() - idle0)
            clients.check("StartSurfaceSampling", MinDistanceMm=MIN_DISTANCE_MM)
            if not _wait(
                lambda: clients is not None and clients.check("GetStatus")["SurfacePoints"] == "1", 5.0
            ):
                raise RuntimeError("sampling did not take the stylus's first point")
            pids = {"registration-service": procs[2].pid, "tracker-server": procs[1].pid}
            cpu0 = {name: _cpu_seconds(pid) for name, pid in pids.items()}
            wall0 = time.monotonic()
            with clients.lock:
                tips0, frames0 = len(clients.tips), len(clients.frames)
            trips: list[float] = []
            fit_ms: list[float] = []
            latencies = _paint(clients, sim, path[1 : POINTS + 1], PERIOD_S, 1, trips, fit_ms)
            wall = time.monotonic() - wall0
            cpu = {name: 100.0 * (_cpu_seconds(pid) - cpu0[name]) / wall for name, pid in pids.items()}
            with clients.lock:
                tip_rate = (len(clients.tips) - tips0) / wall
                frame_rate = (len(clients.frames) - frames0) / wall
            status = clients.check("GetStatus")
            # faster than the rate bound: how often the live registration is updated while points pour in
            with clients.lock:
                live0 = len(clients.live)
            fast0 = time.monotonic()
            _paint(clients, sim, path[POINTS + 1 :], FAST_PERIOD_S, POINTS + 1)
            time.sleep(0.3)
            with clients.lock:
                fast, last = [], -1
                for arrival, count in clients.live[live0:]:
                    if count != last:  # a new live registration (the outputs are also republished unchanged)
                        fast.append(arrival)
                        last = count
            fast_rate = (len(fast) - 1) / (fast[-1] - fast[0]) if len(fast) > 1 else 0.0
            fast_span = time.monotonic() - fast0
            final = clients.check("GetStatus")
            clients.check("StopSurfaceSampling")
            paintings = []  # painting at the tracker's rate, each run on a fresh set of surface points
            for _ in range(PAINT_RUNS):
                clients.check("ClearPoints", Group="Surface")
                painted = painting_path(bone, int(PAINT_S * rate_hz))
                sim.place_tip(painted[0])
                time.sleep(0.3)
                clients.check("StartSurfaceSampling", MinDistanceMm=PAINT_MIN_DISTANCE_MM)
                time.sleep(1.0)  # the session files ClearPoints rewrites are written meanwhile
                paintings.append(paint_at_frame_rate(clients, sim, painted[1:], rate_hz, procs[2].pid))
                clients.check("StopSurfaceSampling")
        finally:
            if clients is not None:
                with contextlib.suppress(Exception):
                    clients.close()
            sim.close()
            stop_processes(procs)
    got = [v for v in latencies if v is not None]
    return {
        "rate_hz": rate_hz,
        "latency_ms": got,
        "missing": len(latencies) - len(got),
        "cpu": cpu,
        "tip_rate": tip_rate,
        "idle_tip_rate": idle_tip_rate,
        "round_trip_ms": trips,
        "fit_ms": fit_ms,
        "idle_round_trip_ms": idle_trips,
        "frame_rate": frame_rate,
        "fits": int(status.get("LiveFits", "0")),
        "withheld": int(status.get("LiveWithheld", "0")),
        "points": int(status.get("SurfacePoints", "0")),
        "fast_rate": fast_rate,
        "fast_span_s": fast_span,
        "fast_points": int(final.get("SurfacePoints", "0")) - int(status.get("SurfacePoints", "0")),
        "fits_total": int(final.get("LiveFits", "0")),
        "withheld_total": int(final.get("LiveWithheld", "0")),
        "paintings": paintings,
    }


def measure() -> list[dict[str, Any]]:
    load = os.getloadavg()[0]
    runs = [measure_rate(rate) for rate in RATES_HZ]
    for run in runs:
        run["load"] = load
        run["load_end"] = os.getloadavg()[0]
    return runs


def live_markdown(runs: list[dict[str, Any]]) -> tuple[list[str], list[tuple[str, bool, str]]]:
    out = [
        f"Live registration through the real processes (vicra-sim over TCP, tracker-server, registration-service, "
        f"OpenIGTLink clients in the bench process; bench/guidance_live.py): after the landmark registration, "
        f"StartSurfaceSampling (MinDistanceMm {MIN_DISTANCE_MM:g}) while the stylus moves to a new point of the bundled "
        f"femur every {PERIOD_S:g} s ({POINTS} points); latency = a client's arrival of ReferenceToRas (Live=1) with the "
        "new PointCount minus its arrival of the first tracker frame at the new place (StylusTipToReference). Then "
        f"{FAST_POINTS} points at one per {FAST_PERIOD_S:g} s.",
        "",
        "| tracker rate | latency median | p99 | max | live fits / points | withheld | CPU registration-service | CPU "
        "tracker-server | GetStatus round trip, idle / painting (median, max) | StylusTipToRas/s idle / painting | "
        "live updates/s, points at 25/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    checks: list[tuple[str, bool, str]] = []
    for run in runs:
        lat = np.array(run["latency_ms"]) if run["latency_ms"] else np.array([np.nan])
        out.append(
            f"| {run['rate_hz']} Hz | {np.median(lat):.0f} ms | {np.percentile(lat, 99):.0f} ms | {lat.max():.0f} ms | "
            f"{run['fits']} / {run['points']} | {run['withheld']} ({run['missing']} points without an update) | "
            f"{run['cpu']['registration-service']:.0f}% | {run['cpu']['tracker-server']:.0f}% | "
            f"{np.median(run['idle_round_trip_ms']):.1f} / {np.median(run['round_trip_ms']):.1f} ms (max "
            f"{max(run['round_trip_ms']):.0f} ms) | {run['idle_tip_rate']:.1f} / {run['tip_rate']:.1f} "
            f"({run['frame_rate']:.1f} tracker frames/s) | {run['fast_rate']:.1f} |"
        )
    rates = ", ".join(f"{r['fast_rate']:.1f}/s at {r['rate_hz']} Hz" for r in runs)
    checks.append(
        (
            "live registration ≥ 5 Hz while points come in (points at 25/s)",
            all(r["fast_rate"] >= 5.0 for r in runs),
            rates,
        )
    )
    starved = ", ".join(
        f"{r['tip_rate']:.1f} vs {r['idle_tip_rate']:.1f}/s idle at {r['rate_hz']} Hz" for r in runs
    )
    checks.append(
        (
            "the loop and the tracker subscription are not starved: StylusTipToRas while painting ≥ 90% of its idle rate",
            all(r["tip_rate"] >= 0.9 * r["idle_tip_rate"] for r in runs),
            starved,
        )
    )
    withheld = ", ".join(f"{r['withheld_total']} of {r['fits_total']}" for r in runs)
    checks.append(
        (
            "no live fit withheld while painting on the bone",
            all(r["withheld_total"] == 0 for r in runs),
            withheld,
        )
    )
    out += [
        "",
        f"Painting at the tracker's rate: after ClearPoints, StartSurfaceSampling (MinDistanceMm "
        f"{PAINT_MIN_DISTANCE_MM:g}) while the simulated stylus is placed at a new point every tracker frame for "
        f"{PAINT_S:g} s (a walk over well-spread points of the bone); a new place = a tracker frame whose "
        "StylusTipToReference moved; latency = the client's arrival of the live ReferenceToRas with that point's "
        "PointCount minus the arrival of that frame (a place is matched to the tip before painting began, so the "
        "first new place counts); CPU = registration-service's over the painting. A live fit needs three surface "
        "points: the sample that makes the second has none, and no latency.",
        "",
        "| tracker rate, run | tracker frames/s | new places seen | samples collected (from the third point on) | "
        "live fits published | samples/s | fits/s | latency median | p99 | max | CPU registration-service | "
        "withheld |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        for k, p in enumerate(run["paintings"], start=1):
            lat = np.array(p["latency_ms"]) if p["latency_ms"] else np.array([np.nan])
            out.append(
                f"| {run['rate_hz']} Hz, {k} | {p['frame_rate']:.1f} | {p['places']} | {p['collected']} "
                f"({p['fittable']}) | {p['fits_published']} | {p['samples_per_s']:.1f} | {p['fits_per_s']:.1f} | "
                f"{np.median(lat):.0f} ms | {np.percentile(lat, 99):.0f} ms | {lat.max():.0f} ms | {p['cpu']:.0f}% | "
                f"{p['withheld']} |"
            )

    def over_runs(run: dict[str, Any], value: Any) -> tuple[float, float]:
        """The median over a rate's painting runs of ``value(painting)`` and the worst (the largest)."""
        values = [float(value(p)) for p in run["paintings"]]
        return float(np.median(values)), max(values)

    def unfitted(p: dict[str, Any]) -> int:
        return int(p["fittable"] - p["fits_published"])

    def p99(p: dict[str, Any]) -> float:
        return float(np.percentile(p["latency_ms"], 99)) if p["latency_ms"] else float("inf")

    judged = f"median of {PAINT_RUNS} runs at each rate, the worst run in brackets"
    for title, value, limit, unit in (
        (
            "every new sample fitted and published: samples from the third point on left without a fit",
            unfitted,
            0,
            "",
        ),
        ("p99 new sample → live ReferenceToRas at a client ≤ 25 ms", p99, 25.0, " ms"),
        ("registration-service ≤ 25% of one core", lambda p: p["cpu"], 25.0, "%"),
    ):
        figures = [(over_runs(run, value), run["rate_hz"]) for run in runs]
        checks.append(
            (
                f"painting at the tracker's rate: {title} ({judged})",
                all(median <= limit for (median, _), _ in figures),
                ", ".join(
                    f"{median:.0f}{unit} ({worst:.0f}{unit}) at {rate} Hz"
                    for (median, worst), rate in figures
                ),
            )
        )
    out += [
        "",
        f"1-minute load average {runs[0]['load']:.1f} at the start and {runs[-1]['load_end']:.1f} at the end (2 cores "
        "shared with other work). A live fit that "
        "fails the quality gates is never sent (the withheld column counts them; the tests provoke them with points "
        "6 mm off the bone).",
    ]
    return out, checks
