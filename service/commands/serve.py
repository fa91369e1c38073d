"""`hybrid-predict serve`: the long-running prediction daemon (service.daemon)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any

from detectors.online import Statistic
from service.cli import HelpFormatter
from service.errors import UserError
from service.policy import Policy
from service.zenoh_session import add_zenoh_arguments, open_session

DESCRIPTION = """\
Serve predictions for every scene whose observations arrive on PREFIX/SCENE/obs
(the replay command publishes them; schema in the README and replay/stream/wire.py).
Per frame: validate -> track store (Kalman per agent) -> online failure
detector with the new observation -> one batched social-LSTM pass -> the cvxpy
planner for agents whose detector fired -> PREFIX/SCENE/pred -> Rerun -> the
decision log. Status every second on PREFIX/status/INSTANCE (msgpack: frames
in / predicted / skipped, rejections by reason, agents per source, switches,
latency percentiles per stage), with a liveliness token on the same key while
alive. SIGINT/SIGTERM: finish the frame in hand, flush the recording and the
decision log, exit 0; exit 3 when a sink failed (a full or read-only disk: the
predictions went on, the incomplete file is left as NAME.part), exit 2 for a
bad argument.

Models: --models DIR (default runs/service-models). When DIR does not exist it
gets a copy of the default models shipped with the package (trained on the
generated data by the default recipe), or where other models are asked for
they are trained first (four to six minutes on two cores, once); later starts
load them in seconds. The LSTM runs on ONNX
Runtime, exported from its weights at start (--lstm-engine torch: on torch).

--config FILE is a JSON object of settings (keys: prefix, instance, scenes,
detector, policy, switch_back_frames, start_on_plan_share, plan_agents,
torch_threads, calibrate,
block_when_congested, status_period_s, map_query_timeout_s, log_every_s,
max_scenes, scene_idle_s, max_frame_jump); command-line options override it.
--scenes is a key expression for the scene name, e.g. 'junction-$*' ($*
matches part of a name): instances
with disjoint --scenes split the scenes between them through Zenoh's routing
(e.g. all joined to a router).
--policy e2e (never switch), plan (always the planner) and cv (the Kalman
filter alone) give the baselines that `hybrid-predict evaluate` compares with.
Under the hybrid, once a scene's LSTM has failed on more than
--start-on-plan-share (0.5) of its agents' first 3 s, new agents start on the
planner and none returns to e2e until the share is a posterior std below it
again (1: never).
The published stds are calibrated online (adaptive conformal per source and
horizon step, from the models' calibration.json where there is one) so that
their 1- and 2-sigma regions cover what is observed at their nominal rates,
under shift too; --raw-std publishes the predictors' own.

examples:
  hybrid-predict serve --rerun-save demo.rrd --decision-log decisions.msgpack
  hybrid-predict serve --models runs/service-models --scenes 'roundabout-$*' \\
      --mode client --connect tcp/10.0.0.5:7447 --instance east-1
  hybrid-predict serve --config serve.json --zenoh-config zenoh.json5 \\
      --rerun-connect rerun+http://127.0.0.1:9876/proxy
"""

LSTM_ENGINES = ("onnx", "torch")  # service.models.LstmEngine, named here to import no torch

SINK_FAILED_EXIT = 3  # every frame was served, but a recording or log is incomplete

SETTINGS = (
    "prefix",
    "instance",
    "scenes",
    "detector",
    "policy",
    "switch_back_frames",
    "start_on_plan_share",
    "calibrate",
    "route_modes",
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve",
        help="run the prediction daemon on Zenoh",
        description=DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    p.add_argument("--config", type=Path, default=None, help="JSON settings file")
    p.add_argument("--models", type=Path, default=Path("runs/service-models"), help="models folder")
    p.add_argument("--work", type=Path, default=Path("runs"), help="generated data for training")
    p.add_argument(
        "--lstm-engine",
        choices=LSTM_ENGINES,
        default="onnx",
        help="what runs the LSTM: ONNX Runtime (exported at start) or torch",
    )
    out = p.add_mutually_exclusive_group()
    out.add_argument("--rerun-save", type=Path, default=None, help="write a Rerun .rrd file")
    out.add_argument("--rerun-connect", default=None, metavar="URL", help="stream to a viewer")
    p.add_argument("--decision-log", type=Path, default=None, help="write the decision log")
    p.add_argument("--prefix", default=None, help="key prefix (default hp)")
    p.add_argument("--instance", default=None, help="instance name (default HOST-PID)")
    p.add_argument("--scenes", default=None, metavar="KEYEXPR", help="scenes to serve (default *)")
    p.add_argument(
        "--detector", choices=[s.value for s in Statistic], default=None, help="online detector"
    )
    p.add_argument("--policy", choices=[p.value for p in Policy], default=None, help="switching")
    p.add_argument("--switch-back-frames", type=int, default=None, help="frames to regain e2e")
    p.add_argument(
        "--start-on-plan-share",
        type=float,
        default=None,
        metavar="SHARE",
        help="the scene's e2e failure share above which new agents start on the planner",
    )
    p.add_argument(
        "--raw-std",
        dest="calibrate",
        action="store_const",
        const=False,
        default=None,
        help="publish the predictors' own stds, not the online-calibrated ones",
    )
    p.add_argument(
        "--route-modes",
        type=int,
        default=None,
        metavar="K",
        help="publish the predictions of up to K ways per agent: its route's and K - 1 "
        "other ways it may take, each with its e2e prediction (default 3; 1: none)",
    )
    p.add_argument(
        "--route-prior",
        type=Path,
        action="append",
        default=None,
        metavar="FILE",
        help="route frequencies of a map (`routes prior`); repeat for several maps: a scene's "
        "route belief starts from the one counted for its map's routes (default uniform). "
        "It makes the published route right more often before a fork, not the predicted "
        "trajectories better (README, Routes)",
    )
    add_zenoh_arguments(p, "listen")
    p.set_defaults(run=run)


def serve_config(args: argparse.Namespace):  # noqa: ANN201 (ServeConfig, imported lazily)
    from service.daemon import ServeConfig

    try:
        config = ServeConfig()
        if args.config is not None:
            try:
                doc = json.loads(args.config.read_text())
            except OSError as exc:
                raise UserError(f"--config {args.config}: {exc.strerror}") from None
            except json.JSONDecodeError as exc:
                raise UserError(f"--config {args.config}: not JSON: {exc}") from None
            config = ServeConfig.from_json(doc, str(args.config))
        overrides = {k: getattr(args, k) for k in SETTINGS if getattr(args, k) is not None}
        if args.route_prior is not None:
            from replay.routes.prior import PriorFileError, RoutePrior

            try:
                overrides["route_priors"] = tuple(RoutePrior.load(p) for p in args.route_prior)
            except PriorFileError as exc:
                raise UserError(f"--route-prior: {exc}") from None
        return replace(config, **overrides)
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _check_outputs(args: argparse.Namespace) -> None:
    """The recording's and the log's paths, before anything is loaded."""
    given = {"--rerun-save": args.rerun_save, "--decision-log": args.decision_log}
    outputs = {flag: path for flag, path in given.items() if path is not None}
    for flag, path in outputs.items():
        if not path.parent.is_dir():
            raise UserError(f"{flag} {path}: folder {path.parent} does not exist")
        if path.is_dir():
            raise UserError(f"{flag} {path} is a folder")
    if len(outputs) == 2 and args.rerun_save.resolve() == args.decision_log.resolve():
        raise UserError(f"--rerun-save and --decision-log are the same file ({args.rerun_save})")
    for flag, path in outputs.items():
        if path.exists():
            print(f"serve: {flag} {path} exists: this run replaces it when it stops",
                  file=sys.stderr)  # fmt: skip


def _stop_requests() -> tuple[threading.Event, dict[int, Any]]:
    """SIGINT and SIGTERM while starting up (models, ONNX export, the planner
    process: seconds) set the returned event instead of interrupting an import
    or a load half-way; and the handlers they had."""
    asked = threading.Event()

    def ask(signum: int, _frame: Any) -> None:
        if not asked.is_set():
            print(f"serve: {signal.Signals(signum).name} while starting: stopping once started",
                  file=sys.stderr)  # fmt: skip
        asked.set()

    return asked, {sig: signal.signal(sig, ask) for sig in (signal.SIGINT, signal.SIGTERM)}


def run(args: argparse.Namespace) -> int:
    stop, original_handlers = _stop_requests()
    try:
        return _serve(args, stop, original_handlers)
    finally:
        for sig, handler in original_handlers.items():
            signal.signal(sig, handler)


def _serve(args: argparse.Namespace, stop: threading.Event, original_handlers: dict) -> int:
    from replay.files import OutputBusy
    from service.daemon import Service
    from service.offline.first_use import ensure_models

    config = serve_config(args)
    _check_outputs(args)
    try:
        models = ensure_models(args.models, args.work, lstm=args.lstm_engine)
    except (ValueError, OSError) as exc:
        raise UserError(f"--models {args.models}: {exc}") from None
    if stop.is_set():  # nothing written yet
        print("serve: stopped while starting: nothing was served", file=sys.stderr)
        return 0
    rerun = None
    if args.rerun_save is not None or args.rerun_connect is not None:
        from service.rerun_log import RerunLog

        try:
            rerun = RerunLog(save_path=args.rerun_save, connect_url=args.rerun_connect)
        except OutputBusy as exc:
            raise UserError(f"--rerun-save: {exc}") from None
        except (ValueError, OSError) as exc:
            raise UserError(str(exc)) from None
    try:
        session = open_session(args)
    except BaseException:
        if rerun is not None:
            rerun.discard()
        raise
    try:
        try:
            service = Service(session, models, config, rerun, args.decision_log)
        except OSError as exc:
            if rerun is not None:
                rerun.discard()
            raise UserError(f"--decision-log {args.decision_log}: cannot write it: {exc}") from None
        status = service.start().run_until_signal(stop, original_handlers)
    finally:
        session.close()
    print(
        f"serve: {status['frames_in']} frames in, {status['frames_predicted']} predicted, "
        f"{status['frames_skipped']} skipped, {status['frames_missing']} missing, "
        f"rejected {status['rejected'] or 'none'}, "
        f"{status['switches']} switches to the planner",
        file=sys.stderr,
    )
    if status["sink_errors"]:
        failed = ", ".join(f"{sink} ({n} errors)" for sink, n in status["sink_errors"].items())
        print(f"serve: output incomplete: {failed}", file=sys.stderr)
        return SINK_FAILED_EXIT
    return 0
