"""What every replay file shares: colours, entity paths, the map, the viewer's layout
(blueprints) and the writing of a recording to an .rrd file. Coordinates: x = column,
y = row (pointing down, as in the map file), one cell = one unit."""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from racelog.errors import WriteFailed
from racelog.model.track import FREE, GOAL, START, WALL, Track
from racelog.store.runs import write_atomic
from racelog.views import rerun_columns as cols

CELL_COLORS = {
    WALL: (60, 60, 60),
    FREE: (235, 235, 230),
    START: (150, 70, 200),
    GOAL: (40, 170, 70),
}


AGENT_COLORS = [
    (31, 119, 180),
    (255, 127, 14),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
    (44, 160, 44),
]


COLOR_NAMES = ["blue", "orange", "red", "purple", "brown", "pink", "olive", "cyan", "green"]


EXPERT_COLOR = (0, 0, 0)


def log_map(rec: rr.RecordingStream, track: Track) -> None:
    """The map as an image, one pixel per cell, shifted so cell (x, y) is centred on (x, y)."""
    entities = _MAP_ENTITIES.get(track.sha256)
    if entities is None:  # built once per map: building the image costs more than logging it
        palette = np.array([CELL_COLORS[c] for c in range(4)], dtype=np.uint8)
        image = rr.Image(
            palette[track.grid], color_model="RGB", draw_order=-10.0, magnification_filter="Nearest"
        )
        shift = rr.Transform3D(translation=[-0.5, -0.5, 0.0])
        entities = [("map", cols.converted(shift)), ("map/cells", cols.converted(image))]
        _MAP_ENTITIES[track.sha256] = entities
    for path, components in entities:
        cols.log_static(rec, path, components)


_MAP_ENTITIES: dict[str, list[tuple[str, object]]] = {}  # by map sha256


APPLICATION = "racelog"


TRAIL = 100  # moves in a car's trail (the whole route is drawn faint beside it)


EPISODE_BASE = "episodes/episode"  # one entity path in every episode file: one cached blueprint


EXPERT_BASE = "episodes/expert-optimal-path"


# The motion panel's three lines (instances of plots/motion, in this order) and colours.
MOTION = [
    ("speed", (31, 119, 180)),  # max(|vx'|, |vy'|)
    ("vx", (44, 160, 44)),
    ("vy", (255, 127, 14)),
]


MOTION_SERIES = [("speed max(|vx|, |vy|)" if n == "speed" else n, c) for n, c in MOTION]


# The action classes' point series: instance i of plots/action_class is the class of code i.
CLASS_SERIES = [("optimal", (44, 160, 44)), ("secure", (240, 170, 0)), ("fatal", (214, 39, 40))]


CLASS_CODES = {name: code for code, (name, _) in enumerate(CLASS_SERIES)}


REWARD = [("reward", (120, 60, 160))]


def steps_axis(n: int) -> rrb.TimeAxis:
    """An x axis over the whole episode (or run): the file opens with everything in view."""
    return rrb.TimeAxis(
        view_range=rrb.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seq=0),
            end=rrb.TimeRangeBoundary.absolute(seq=max(int(n), 1)),
        )
    )


def _trail_ranges(bases: list[str]) -> dict[str, rrb.VisibleTimeRanges]:
    """Per trail entity, the visible time range of its last TRAIL segments."""
    last = rrb.VisibleTimeRanges(
        rrb.VisibleTimeRange(
            "step",
            start=rrb.TimeRangeBoundary.cursor_relative(seq=-(TRAIL - 1)),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
    )
    return {f"{base}/trail": last for base in bases}


def track_beside(right, bases: list[str]) -> rrb.Blueprint:
    """The track (with the trails of the episodes under ``bases``) left of ``right``."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(
                name="track",
                origin="/",
                contents=["map/**", "episodes/**"],
                overrides=_trail_ranges(bases),
            ),
            right,
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="step", play_state="following", state="collapsed"),
        collapse_panels=True,
    )


ARROW_COLORS = [(30, 30, 200), (0, 160, 220), (230, 60, 0)]  # velocity, chosen, applied


def new_recording(layout: rrb.Blueprint | None = None):
    """A recording held in memory until write_file (with ``layout`` as the default
    blueprint): through rerun's file sink a small file costs 1.1-1.2x the CPU
    (benchmarks/bench_replay.py), and on a full disk the sink can stall, where a write
    of the finished bytes fails with a plain OSError."""
    rec = rr.RecordingStream(APPLICATION, recording_id=str(uuid.uuid4()), send_properties=False)
    memory = rec.memory_recording()
    if layout is not None:
        rr.send_blueprint(layout, make_active=False, make_default=True, recording=rec)
    return rec, memory


def write_file(path: Path, rec: rr.RecordingStream, memory) -> Path:
    """A recording's bytes (with rerun's footer) into ``path``, whole or not at all."""
    data = memory.drain_as_bytes()
    rec.disconnect()
    try:
        write_atomic(path, data, durable=False)
    except OSError as exc:
        raise WriteFailed(f"cannot write the replay {path}: {exc.strerror or exc}") from None
    return path
