"""What every drivirl node shares: QoS profiles, topic names, and a main() wrapper that turns
drivirl errors into one clear line instead of a traceback."""
from __future__ import annotations

import gc
import signal
import sys
import time
from collections.abc import Callable

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from drivirl_nodes.core.errors import DrivirlError

TOPIC_CLOCK = "/clock"
TOPIC_TRAFFIC = "/traffic"
TOPIC_FORECAST = "/forecast"
TOPIC_CANDIDATES = "/planner/candidates"
TOPIC_PLAN = "/planner/plan"
TOPIC_MARKERS = "/markers"
TOPIC_WEIGHTS = "/reward_weights"
TOPIC_DIAGNOSTICS = "/diagnostics"
TOPIC_ROAD = "/road"
TOPIC_ONLINE_CURVE = "/online_curve"           # trainer online mode: OnlineCurvePoint
TOPIC_WORLD_START = "/closed_loop/world_start"  # replay -> planner, closed loop (latched)
TOPIC_REFERENCE = "/planner/reference"         # planner -> replay, closed loop (latched)
TOPIC_RECORDER_WRITTEN = "/recorder/written"   # std_msgs/Int64: last /traffic frame in the bag
TOPIC_REPLAY_STATUS = "/replay/status"         # std_msgs/String, latched: "key=value ..."
ACK_EVERY_FRAMES = 5      # the recorder acknowledges at least every this many written frames
ACK_PERIOD_S = 0.05       # ... and on this timer (the tail of a stream)


def stream_qos(depth: int = 100) -> QoSProfile:
    """Reliable, keep-last: /clock, /traffic, /forecast, /planner/*, /markers."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def forecast_qos(depth: int = 100) -> QoSProfile:
    """Reliable + transient-local, keep-last ``depth``: /forecast. A planner whose subscription
    DDS matches after the forecaster's first forecasts (discovery under load takes seconds) still
    gets them, instead of waiting forever for those cycles."""
    return latched_qos(depth)


def latched_qos(depth: int = 1) -> QoSProfile:
    """Reliable + transient-local: /road, /reward_weights (a late subscriber gets the last ones)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def sent_unix_s(info) -> float:
    """When a received message was published [s, system clock]: its DDS source timestamp
    (``info``: the message info of a two-argument subscription callback)."""
    return int(info["source_timestamp"]) * 1e-9


def freeze_start_up_heap(logger) -> None:
    """Collect once, then move everything alive after start-up (imports, numba's dispatchers,
    a replay's thousands of messages) out of the garbage collector's reach: a full collection
    over that heap stalls a node for ~90 ms (the replay, measured), which at 10x is a whole
    planning period's worth of snapshots published late in one burst. Logged with its size, at
    DEBUG (``--ros-args --log-level debug``): a detail, not news for every run."""
    t0 = time.perf_counter()
    gc.collect()
    full_ms = (time.perf_counter() - t0) * 1e3
    gc.freeze()
    logger.debug(f"start-up heap frozen: {gc.get_freeze_count()} objects out of the garbage "
                f"collector's passes (a full pass over them took {full_ms:.0f} ms)")


def parameter_error(exc: Exception) -> str | None:
    """One line for rclpy's parameter exceptions (a ``-p rate:=fast`` of the wrong type, a
    value out of range), None for any other exception."""
    if isinstance(exc, ParameterException):
        text = " ".join(str(exc.args[0] if exc.args else exc).split())
        return f"parameter: {text.replace('Trying to set', 'cannot set')}"
    return None


def stopped_mid_call(exc: Exception) -> bool:
    """True for rcl's 'context is invalid' error once SIGTERM/SIGINT has shut the context down
    while the node was between ``rclpy.ok()`` and a publish: that is the node stopping, not a
    failure (a traceback there would read as a crash in every clean shutdown)."""
    return type(exc).__name__ == "RCLError" and not rclpy.ok()


def run(make_node: Callable, args=None, *, signal_handlers: bool = True) -> int:
    """init -> construct -> spin -> clean shutdown. DrivirlError or a wrongly typed parameter:
    one line on stderr, exit 2. ``signal_handlers=False``: rclpy keeps its hands off SIGINT
    and SIGTERM (both raise KeyboardInterrupt here unless the node installs its own), so the
    node's ``close`` can still publish on the way out."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.ALL if signal_handlers
               else SignalHandlerOptions.NO)
    if not signal_handlers:
        signal.signal(signal.SIGTERM, signal.default_int_handler)
    node = None
    code = 0
    try:
        node = make_node()
        freeze_start_up_heap(node.get_logger())
        if hasattr(node, "run"):
            node.run()
        else:
            rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except DrivirlError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        code = 2
    except Exception as exc:
        if stopped_mid_call(exc):
            pass
        else:
            line = parameter_error(exc)
            if line is None:
                raise
            print(f"error: {line}", file=sys.stderr, flush=True)
            code = 2
    finally:
        if node is not None:
            if hasattr(node, "close"):
                node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


def warn_malformed(logger, throttle, count: int, topic: str, exc: Exception) -> int:
    """A refused message: counted (the new count is returned), one warning per topic and field
    and second (``throttle``: ``pipeline.online.WarningThrottle``), with how many it held back."""
    count += 1
    held = throttle.ready((topic, getattr(exc, "field", "")), time.monotonic())
    if held is not None:
        more = f"; {held} more like it held back" if held else ""
        logger.warning(f"ignored malformed {topic} message ({count} refused so far{more}): {exc}")
    return count
