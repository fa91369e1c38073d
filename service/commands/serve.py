"""`hybrid-predict serve`: the long-running prediction daemon (service.daemon)."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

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
            from replay.routes.prior import RoutePrior

            overrides["route_priors"] = tuple(RoutePrior.load(p) for p in args.route_prior)
        return replace(config, **overrides)
    except ValueError as exc:
        raise UserError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    from service.daemon import Service
    from service.offline.first_use import ensure_models

    config = serve_config(args)
    for path in (args.rerun_save, args.decision_log):
        if path is not None and not path.parent.is_dir():
            raise UserError(f"{path}: folder {path.parent} does not exist")
    try:
        models = ensure_models(args.models, args.work, lstm=args.lstm_engine)
    except (ValueError, OSError) as exc:
        raise UserError(f"--models {args.models}: {exc}") from None
    rerun = None
    if args.rerun_save is not None or args.rerun_connect is not None:
        from service.rerun_log import RerunLog

        try:
            rerun = RerunLog(save_path=args.rerun_save, connect_url=args.rerun_connect)
        except (ValueError, OSError) as exc:
            raise UserError(str(exc)) from None
    session = open_session(args)
    try:
        try:
            service = Service(session, models, config, rerun, args.decision_log)
        except OSError as exc:
            if rerun is not None:
                rerun.close()
            raise UserError(f"--decision-log {args.decision_log}: cannot write it: {exc}") from None
        status = service.start().run_until_signal()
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
