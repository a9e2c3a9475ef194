"""The learning curve of a training run, for its model card: a PNG and a markdown table.

Reads the run folder's ``metrics.csv`` (written by ``lasernet train``): training loss parts every
``log_every`` steps and validation AP rows. The PNG has the total loss (left: the running mean of
``SMOOTH`` logged rows, since one row at batch 2 is mostly noise; a log scale while every value is
positive, a linear one once the loss goes negative, as the Laplace NLL does when σ shrinks) and the
validation AP@40 per class (right); the table lists, at each validation, the step, elapsed time, the
learning rate, the training loss (mean of the rows since the previous validation) and the AP, and, when
the rows record it (runs since 2026-12-22), what each validation was measured on: a run resumed onto another
validation split holds AP of two kinds, and the script says so. A run with ``validation.mirror`` (since
2026-12-23) also has the AP on the mirrored frames, one with ``validation.sides`` (since 2026-12-24) the AP of
the side quarters: the table adds those columns and the PNG draws them in lighter shades of each class's
colour (mirrored the lighter).

A run that went on as a new run (``init_weights_from`` its last checkpoint, e.g. a fine-tune with another
loss) follows with ``--then RUN_DIR``: its steps and times continue from the run before it.

Usage: ``python benchmarks/learning_curve.py RUN_DIR [--then RUN_DIR ...] --png models/learning_curve.png``
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path
from typing import Any

from PIL import Image, ImageDraw

CLASSES = ("vehicle", "pedestrian", "bike")
#: metrics.csv columns that hold words, not numbers
TEXT_FIELDS = ("phase", "val_split", "session")
COLOURS = {"vehicle": (220, 60, 60), "pedestrian": (60, 140, 220), "bike": (60, 170, 90)}
#: the validation rows' optional AP columns (``ap40_<class><suffix>``): (suffix, name, how much lighter)
EXTRA_AP = (("_mirrored", "mirrored", 0.55), ("_sides", "sides", 0.3))


def read_metrics(run: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(training rows, validation rows) of ``run/metrics.csv``, numbers as floats (NaN where empty); a
    validation row's ``validated_on`` is ``sim-val-v2, 100 frames``, or "" where the file does not say.

    ``elapsed_s`` is made cumulative over the sessions of a resumed run: each ``lasernet train --resume``
    process counts from 0, so a new session continues from the last time of the session before. A session
    is told by the ``session`` column (its process's start, since 2026-12-25); in rows without one, by a
    drop of ``elapsed_s`` (which misses a session whose first row comes later than the last row before it).
    """
    train, val = [], []
    offset, previous = 0.0, 0.0
    session: str | None = None
    with open(run / "metrics.csv", newline="") as handle:
        for row in csv.DictReader(handle):
            values: dict[str, Any] = {
                k: float(v) if v not in ("", None) else math.nan
                for k, v in row.items()
                if k not in TEXT_FIELDS
            }
            if row["phase"] == "val":
                split = row.get("val_split") or ""
                frames = values.get("val_frames", math.nan)
                values["validated_on"] = f"{split}, {int(frames)} frames" if math.isfinite(frames) else split
            elapsed = values.get("elapsed_s", math.nan)
            if not math.isnan(elapsed):
                marked = row.get("session") or ""
                new_session = (marked != session) if marked and session is not None else elapsed < previous
                if new_session:
                    offset += previous
                session = marked
                previous = elapsed
                values["elapsed_s"] = elapsed + offset
            (val if row["phase"] == "val" else train).append(values)
    return train, val


def chain(runs: list[tuple[list[dict[str, Any]], list[dict[str, Any]]]]):
    """One (training rows, validation rows) of runs that each started where the one before ended: every
    run's steps and elapsed times are offset by the last training row of the runs before it."""
    train_all: list[dict[str, Any]] = []
    val_all: list[dict[str, Any]] = []
    step0 = time0 = 0.0
    for train, val in runs:
        for rows, into in ((train, train_all), (val, val_all)):
            into.extend({**r, "step": r["step"] + step0, "elapsed_s": r["elapsed_s"] + time0} for r in rows)
        if train:
            step0, time0 = train_all[-1]["step"], train_all[-1]["elapsed_s"]
    return train_all, val_all


def _panel(draw: ImageDraw.ImageDraw, box, xs, series, *, log: bool, title: str, y_range=None) -> None:
    left, top, right, bottom = box
    draw.rectangle(box, outline=(90, 90, 90))
    draw.text((left + 4, top - 14), title, fill=(0, 0, 0))
    points = [
        (x, y)
        for values, _ in series
        for x, y in zip(xs[id(values)], values, strict=True)
        if math.isfinite(y)
    ]
    if not points:
        return
    fy = (lambda v: math.log10(max(v, 1e-6))) if log else (lambda v: v)
    x_lo, x_hi = 0.0, max(p[0] for p in points) or 1.0
    if y_range is None:
        y_lo, y_hi = min(fy(p[1]) for p in points), max(fy(p[1]) for p in points)
    else:
        y_lo, y_hi = y_range
    y_hi = y_hi if y_hi > y_lo else y_lo + 1.0

    def at(x: float, y: float) -> tuple[float, float]:
        return (
            left + (right - left) * (x - x_lo) / (x_hi - x_lo),
            bottom - (bottom - top) * (fy(y) - y_lo) / (y_hi - y_lo),
        )

    for k in range(5):
        value = y_lo + (y_hi - y_lo) * k / 4
        _, y = at(x_lo, 10**value if log else value)
        draw.line((left, y, right, y), fill=(225, 225, 225))
        draw.text((left + 2, y - 11), f"{10**value:.3g}" if log else f"{value:.2f}", fill=(90, 90, 90))
    draw.text((right - 80, bottom + 2), f"step {int(x_hi)}", fill=(90, 90, 90))
    for values, (name, colour) in series:
        line = [at(x, y) for x, y in zip(xs[id(values)], values, strict=True) if math.isfinite(y)]
        if len(line) > 1:
            draw.line(line, fill=colour, width=2)
        for x, y in line if len(line) < 40 else []:
            draw.ellipse((x - 2, y - 2, x + 2, y + 2), fill=colour)
        if line:
            draw.text((line[-1][0] - 70, line[-1][1] - 14), name, fill=colour)


SMOOTH = 20  # logged rows per point of the loss curve


def loss_curve(total: list[float]) -> tuple[list[float], bool]:
    """The plotted loss: the running mean of the last ``SMOOTH`` finite values at each row (NaN where
    the row's own value is not finite), and whether a log scale can show it (every value positive)."""
    finite: list[float] = []
    smooth = []
    for value in total:
        if math.isfinite(value):
            finite.append(value)
            window = finite[-SMOOTH:]
            smooth.append(sum(window) / len(window))
        else:
            smooth.append(math.nan)
    shown = [v for v in smooth if math.isfinite(v)]
    return smooth, bool(shown) and min(shown) > 0


def plot(train: list[dict[str, Any]], val: list[dict[str, Any]], path: Path) -> None:
    image = Image.new("RGB", (1000, 380), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    total, log = loss_curve([r["total"] for r in train])
    steps_train = [r["step"] for r in train]
    aps = {c: [r.get(f"ap40_{c}", math.nan) for r in val] for c in CLASSES}
    series = [(aps[c], (c, COLOURS[c])) for c in CLASSES]
    for suffix, name, lighter in extra_ap(val):
        series += [
            (
                [r.get(f"ap40_{c}{suffix}", math.nan) for r in val],
                (f"{c} {name}", _lighter(COLOURS[c], lighter)),
            )
            for c in CLASSES
        ]
    steps_val = [r["step"] for r in val]
    xs = {id(total): steps_train, **{id(values): steps_val for values, _ in series}}
    _panel(
        draw,
        (40, 30, 480, 350),
        xs,
        [(total, ("total loss", (40, 40, 40)))],
        log=log,
        title=f"training loss, mean of {SMOOTH} logged rows" + (" (log)" if log else ""),
    )
    _panel(
        draw,
        (540, 30, 980, 350),
        xs,
        series,
        log=False,
        title=f"{' / '.join(validated_on(val)) or 'validation'} BEV AP@40 (0-70 m)",
        y_range=(0.0, 1.0),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path)


def _has(val: list[dict[str, Any]], suffix: str) -> bool:
    return any(math.isfinite(r.get(f"ap40_{c}{suffix}", math.nan)) for r in val for c in CLASSES)


def extra_ap(val: list[dict[str, Any]]) -> list[tuple[str, str, float]]:
    """The :data:`EXTRA_AP` groups some validation row holds (``validation.mirror``, ``validation.sides``)."""
    return [group for group in EXTRA_AP if _has(val, group[0])]


def _lighter(colour: tuple[int, int, int], share: float) -> tuple[int, int, int]:
    return tuple(int(v + share * (255 - v)) for v in colour)  # type: ignore[return-value]


def validated_on(val: list[dict[str, Any]]) -> list[str]:
    """The splits the validation rows record, in order of first use (files before 2026-12-22: none)."""
    names = (r["validated_on"].split(",")[0] for r in val if r["validated_on"])
    return list(dict.fromkeys(names))


def table(train: list[dict[str, Any]], val: list[dict[str, Any]]) -> str:
    """The markdown table; a last column says what each validation was measured on, when rows record it."""
    recorded = any(r["validated_on"] for r in val)
    extra = extra_ap(val)
    lines = [
        "| step | elapsed (min) | lr | train loss | vehicle AP@40 | pedestrian AP@40 | bike AP@40 |"
        + "".join(f" {c}, {name} |" for _, name, _ in extra for c in CLASSES)
        + (" validated on |" if recorded else ""),
        "|---|---|---|---|---|---|---|" + "---|---|---|" * len(extra) + ("---|" if recorded else ""),
    ]
    previous = 0.0
    for row in val:
        window = [r["total"] for r in train if previous < r["step"] <= row["step"]]
        previous = row["step"]
        # A resume validates at its first interval step, right after the checkpoint's own validation:
        # no training rows in between.
        loss = f"{sum(window) / len(window):.3f}" if window else "—"
        last = [r for r in train if r["step"] <= row["step"]]
        lr = last[-1]["lr"] if last else math.nan
        elapsed = last[-1]["elapsed_s"] / 60 if last else math.nan
        cells = [f"{100 * row.get(f'ap40_{c}', math.nan):.1f}" for c in CLASSES]
        for suffix, _, _ in extra:
            cells += [f"{100 * row.get(f'ap40_{c}{suffix}', math.nan):.1f}" for c in CLASSES]
        if recorded:
            cells.append(row["validated_on"] or "not recorded")
        lines.append(
            f"| {int(row['step'])} | {elapsed:.1f} | {lr:.5f} | {loss} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the run folder (holds metrics.csv)")
    parser.add_argument(
        "--then",
        type=Path,
        action="append",
        default=[],
        metavar="RUN_DIR",
        help="a run that went on from the last checkpoint of the one before (repeatable)",
    )
    parser.add_argument("--png", type=Path, default=None, help="write the curve here")
    args = parser.parse_args(argv)
    runs = []
    for run in (args.run, *args.then):
        if not (run / "metrics.csv").is_file():
            parser.error(f"{run}/metrics.csv not found")
        runs.append(read_metrics(run))
        if not runs[-1][0]:
            parser.error(f"{run}/metrics.csv has no training rows")
    train, val = chain(runs)
    kinds = {r["validated_on"] for r in val}
    if len(kinds) > 1:
        print(
            f"warning: the validation rows were measured on {len(kinds)} kinds of data "
            f"({'; '.join(sorted(k or 'not recorded' for k in kinds))}): their AP do not compare across "
            "them (the table's last column says which is which)",
            file=sys.stderr,
        )
    print(table(train, val))
    last = train[-1]
    print(
        f"\n{int(last['step'])} steps in {last['elapsed_s'] / 60:.1f} min, "
        f"last training loss {last['total']:.3f}"
    )
    if args.png is not None:
        plot(train, val, args.png)
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
