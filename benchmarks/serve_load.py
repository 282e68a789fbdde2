"""Load and fault test of ``omg serve`` over loopback ZeroMQ (bounded in requests and time).

    nice -n 10 python benchmarks/serve_load.py [--clients 4] [--requests 200] [--steps 10] [--max-seconds 300]
        [--models shipped,random-S] [--modes sync,async] [--json] [--results benchmarks/results/serve_load.json]

For each model (the model shipped with omg, and a random-init ``S`` model with
the same text encoder) and each mode, a server runs in this process and
``--clients`` threads each send ``--requests`` robot_state_requests through
their own :class:`~omg_core.serve.PlanClient`, as a tracker would: a 50 Hz
frame counter advancing 10 frames per request, its buffer refilled by every
new plan (async replans at 40 buffered frames). While they run, faults are
injected: a thread sends malformed messages (a single frame, version 2, bad
JSON, a zip bomb, NaN history, an oversized payload) and checks each gets an
``error`` reply; another opens connections that send a request and disconnect
before the reply; halfway through, the server is stopped and a new one is
started on the same endpoint (clients time out, retry, and carry on with the
same session). Reported per model and mode: requests/s, round-trip latency
p50/p95/p99, planning latency p50/p95/p99 of new plans, and the plan-id
audit: every id a client received is new (strictly increasing, no
duplicates) and every new plan the server sent to a live client arrived.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("OMG_SHARED", REPO.parent / "shared"))
sys.path.insert(0, str(REPO))

PROMPTS = ["walk forward", "wave both hands", "turn around", "a karate front kick"]


def machine() -> dict[str, Any]:
    import torch

    cpu = platform.processor() or "unknown"
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in text.splitlines():
            if line.startswith("Model name:"):
                cpu = line.split(":", 1)[1].strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "shared": True, "torch": torch.__version__,
            "torch_threads": torch.get_num_threads()}


def random_s_checkpoint(directory: Path) -> Path:
    """A random-init S model with the shipped model's text encoder (the size a laptop user trains)."""
    import torch

    from omg_core.model.denoiser import OMGDenoiser
    from omg_core.model.pretrained import save_pretrained
    from omg_core.motion.normalizer import Normalizer
    from omg_core.plugins import resolve_modalities
    from omg_core.runtime.pipeline import OMG

    shipped = OMG.from_pretrained()
    text_config = shipped.model.modality_configs["text"]
    torch.manual_seed(0)
    model = OMGDenoiser("S", resolve_modalities([text_config]))
    save_pretrained(model, directory, normalizer=Normalizer.from_official_stats(SHARED / "g1" / "stats" / "g1_125d_stats.json"))
    return directory


def percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p95": None, "p99": None}
    array = np.asarray(values) * 1000.0
    return {f"p{q}": round(float(np.percentile(array, q)), 1) for q in (50, 95, 99)}


class Client(threading.Thread):
    """One tracker: requests in a loop; audits the plan ids it receives."""

    def __init__(self, index: int, endpoint: str, history: np.ndarray, requests: int, deadline: float) -> None:
        super().__init__(name=f"client-{index}", daemon=True)
        self.index, self.endpoint, self.history, self.requests, self.deadline = index, endpoint, history, requests, deadline
        self.session = f"load-client-{index}"
        self.timeout_s = 5.0  # bounded: a request lost in the restart window is retried after this
        self.round_trips: list[float] = []
        self.planning: list[float] = []
        self.received: list[int] = []  # ids of new plans, in order
        self.timeouts = self.errors = self.done = 0
        self.problems: list[str] = []
        self.reported_lost: list[int] = []

    def run(self) -> None:
        from omg_core.serve.client import PlanClient, PlanTimeout
        from omg_core.serve.protocol import PlanServerError

        frame, buffered = 0, 0
        with PlanClient(self.endpoint, timeout_s=self.timeout_s, session=self.session) as client:
            while self.done < self.requests and time.monotonic() < self.deadline:
                began = time.perf_counter()
                previous = client.last_plan_id
                try:
                    plan = client.request(
                        self.history, history_fps=30.0, tracker_frame=frame, buffer_remaining_frames=buffered,
                        prompt=PROMPTS[self.index % len(PROMPTS)], metadata={"tracker_fps": 50.0},
                    )
                except PlanTimeout:
                    self.timeouts += 1  # e.g. across the server restart: the same socket retries
                    continue
                except PlanServerError as exc:
                    self.errors += 1
                    self.problems.append(str(exc))
                    continue
                self.round_trips.append(time.perf_counter() - began)
                self.done += 1
                if previous is None or plan.plan_id > previous:
                    if self.received and plan.plan_id <= self.received[-1]:
                        self.problems.append(f"plan id {plan.plan_id} after {self.received[-1]}")
                    self.received.append(plan.plan_id)
                    self.planning.append(plan.planning_latency_seconds)
                    buffered = max(0, round(plan.qpos_36.shape[0] / plan.fps * 50.0) - (frame - plan.request_tracker_frame))
                elif plan.plan_id < previous:
                    self.problems.append(f"plan id went back from {previous} to {plan.plan_id}")
                frame += 10
                buffered = max(0, buffered - 10)
            self.reported_lost = list(client.lost_plan_ids)


def malformed(endpoint: str, history: np.ndarray, stop: threading.Event, report: dict[str, int]) -> None:
    import zmq

    from omg_core.serve.protocol import RobotStateRequest, decode_message, encode_message

    frame0, frame1 = RobotStateRequest(history, history_fps=30.0, tracker_frame=0, request_id="bad").to_message()
    header = json.loads(frame0)
    nan = history.copy()
    nan[0, 0] = np.nan
    cases = [
        [frame0],
        [json.dumps({**header, "version": 2}).encode(), frame1],
        [b"{not json", frame1],
        list(encode_message(header, {"qpos_36_history": np.zeros((2_000_000, 36), np.float32)})),
        list(encode_message(header, {"qpos_36_history": nan})),
        [frame0, os.urandom(20 << 20)],
    ]
    context = zmq.Context.instance()
    index = 0
    while not stop.is_set():
        socket = context.socket(zmq.REQ)
        socket.setsockopt(zmq.LINGER, 0)
        socket.setsockopt(zmq.RCVTIMEO, 10_000)
        socket.connect(endpoint)
        try:
            socket.send_multipart(cases[index % len(cases)])
            reply = socket.recv_multipart()
            header_out, _ = decode_message(reply[0], reply[1])
            report["error_replies" if header_out.get("kind") == "error" else "unexpected_replies"] += 1
        except zmq.Again:
            report["no_reply"] += 1  # the restart window
        finally:
            socket.close()
        index += 1
        stop.wait(0.2)


def disconnecting(endpoint: str, history: np.ndarray, stop: threading.Event, report: dict[str, int]) -> None:
    import zmq

    from omg_core.serve.protocol import RobotStateRequest

    context = zmq.Context.instance()
    while not stop.is_set():
        socket = context.socket(zmq.REQ)
        socket.setsockopt(zmq.LINGER, 0)
        socket.connect(endpoint)
        request = RobotStateRequest(history, history_fps=30.0, tracker_frame=0, metadata={"condition_session_id": "gone"})
        socket.send_multipart(list(request.to_message()))
        socket.close()  # gone before the reply
        report["disconnects"] += 1
        stop.wait(0.5)


def run_mode(planner: Any, mode: str, args: argparse.Namespace, history: np.ndarray) -> dict[str, Any]:
    from omg_core.serve.planner import ServeConfig
    from omg_core.serve.server import PlanServer

    sent: list[tuple[str, int]] = []
    config = ServeConfig(mode=mode, bind="tcp://127.0.0.1:0", steps=args.steps, max_payload_bytes=8 << 20)

    def on_plan(plan: Any) -> None:
        omg = plan.metadata.get("omg", {})
        if omg.get("new_plan"):
            sent.append((omg.get("session"), plan.plan_id))

    server = PlanServer(planner, config, on_plan=on_plan).start()
    endpoint = server.endpoint
    deadline = time.monotonic() + args.max_seconds
    clients = [Client(i, endpoint, history, args.requests, deadline) for i in range(args.clients)]
    faults = {"error_replies": 0, "unexpected_replies": 0, "no_reply": 0, "disconnects": 0}
    stop = threading.Event()
    injectors = [threading.Thread(target=f, args=(endpoint, history, stop, faults), daemon=True)
                 for f in (malformed, disconnecting)]
    began = time.perf_counter()
    for thread in clients + injectors:
        thread.start()
    restarted = None
    while any(c.is_alive() for c in clients):
        time.sleep(0.2)
        done = sum(c.done for c in clients)
        halfway = done >= args.clients * args.requests // 2 or time.monotonic() > deadline - args.max_seconds / 2
        if restarted is None and halfway:
            counters = server.counters
            server.close()
            time.sleep(0.5)  # the endpoint is down for a moment, under load
            server = PlanServer(planner, config.model_copy(update={"bind": endpoint}), on_plan=on_plan).start()
            restarted = {"after_requests": done, "first_server_counters": counters}
    wall = time.perf_counter() - began
    stop.set()
    for thread in injectors:
        thread.join(15)
    final_counters = server.counters
    server.close()
    received = {c.session: c.received for c in clients}
    problems = [p for c in clients for p in c.problems]
    duplicated = sum(len(ids) - len(set(ids)) for ids in received.values())
    lost = [(session, pid) for session, pid in sent if session in received and pid not in received[session]]
    reported = {c.session: set(c.reported_lost) for c in clients}
    newest = {session: max(ids, default=-1) for session, ids in received.items()}
    # a loss counts once the client got a later plan (its reply then reports the loss); one at the very
    # end of a bounded run has no later reply to report it
    silent = [(s, pid) for s, pid in lost if pid not in reported[s] and pid < newest[s]]
    unconfirmed = [(s, pid) for s, pid in lost if pid > newest[s]]
    requests = sum(c.done for c in clients)
    return {
        "mode": mode,
        "requests": requests,
        "wall_s": round(wall, 1),
        "requests_per_s": round(requests / wall, 2),
        "round_trip_ms": percentiles([t for c in clients for t in c.round_trips]),
        "planning_ms": percentiles([t for c in clients for t in c.planning]),
        "new_plans": sum(len(ids) for ids in received.values()),
        "timeouts": sum(c.timeouts for c in clients),
        "error_replies_to_clients": sum(c.errors for c in clients),
        "duplicated_plan_ids": duplicated,
        "lost_plan_ids": lost,  # replies to requests their client had abandoned (timed out)
        "lost_and_not_reported": silent,  # lost without the server telling the client: must be empty
        "lost_at_the_end": unconfirmed,
        "id_problems": problems[:10],
        "faults": faults,
        "restart": restarted,
        "final_server_counters": final_counters,
        "finished_all_requests": requests == args.clients * args.requests,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--requests", type=int, default=200, help="requests per client")
    parser.add_argument("--steps", type=int, default=10, help="DDIM steps per plan")
    parser.add_argument("--max-seconds", type=float, default=300.0, help="bound of each (model, mode) run")
    parser.add_argument("--models", default="shipped,random-S")
    parser.add_argument("--modes", default="sync,async")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--results", type=Path, default=None, help="write the table in benchmarks/results format")
    args = parser.parse_args(argv)

    from omg_core.runtime.pipeline import OMG
    from omg_core.serve.planner import PipelinePlanner

    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.models.split(","):
            pipe = OMG.from_pretrained(None if name == "shipped" else random_s_checkpoint(Path(tmp) / "S"))
            planner = PipelinePlanner(pipe, steps=args.steps)
            history = np.repeat(np.asarray(pipe.robot.stand_qpos, np.float32)[None], 10, axis=0)
            planner.plan(history.astype(np.float64), {"text": PROMPTS[0]}, seed=0)  # warm up (encoder, caches)
            for mode in args.modes.split(","):
                result = run_mode(planner, mode, args, history)
                result.update({"model": name, "parameters": pipe.model.num_parameters()})
                runs.append(result)
                if not args.json:
                    print(json.dumps(result), flush=True)
    report = {"machine": machine(), "args": vars(args) | {"results": str(args.results)}, "runs": runs}
    ok = all(r["duplicated_plan_ids"] == 0 and not r["lost_and_not_reported"] and not r["id_problems"]
             and r["faults"]["unexpected_replies"] == 0 for r in runs)
    report["ok"] = ok
    if args.json:
        print(json.dumps(report, indent=2))
    if args.results is not None:
        table = {
            "benchmark": "serve-load",
            "title": f"omg serve: {args.clients} clients x {args.requests} requests over loopback, round trip by mode",
            "command": "nice -n 10 python benchmarks/serve_load.py --results benchmarks/results/serve_load.json",
            "date": datetime.date.today().isoformat(),
            "machine": report["machine"],
            "source": "docs/serve.md#measured-load",
            "columns": ["run", "requests_per_s", "round_trip_p50_ms", "round_trip_p95_ms", "round_trip_p99_ms",
                        "planning_p50_ms", "planning_p95_ms", "planning_p99_ms", "new_plans", "lost_unreported",
                        "duplicated"],
            "rows": [
                [f"{r['model']} {r['mode']}", r["requests_per_s"], r["round_trip_ms"]["p50"], r["round_trip_ms"]["p95"],
                 r["round_trip_ms"]["p99"], r["planning_ms"]["p50"], r["planning_ms"]["p95"], r["planning_ms"]["p99"],
                 r["new_plans"], len(r["lost_and_not_reported"]), r["duplicated_plan_ids"]]
                for r in runs
            ],
            "plot": {"kind": "barh", "label": "run", "values": ["round_trip_p50_ms", "round_trip_p95_ms",
                                                               "round_trip_p99_ms"], "unit": "ms"},
            "runs": runs,
        }
        args.results.write_text(json.dumps(table, indent=1) + "\n")
    print(f"plan-id audit {'passed' if ok else 'FAILED'}", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
