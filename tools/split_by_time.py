#!/usr/bin/env python3
"""Split a samples CSV (`dtp annotate --samples`, `dtp dataset`) by time.

The first FRACTION of the clip trains, the rest tests, with no step shared:
a sample at step t (15 fps) needs steps t-9 ..= t+15, so it goes to the
training side when t+15 is before the mark, to the test side when t-9 is at
or after it, and to neither when its window straddles the mark. The mark is
FRACTION x the clip's duration, from `--duration` or ffprobe on `--video`.

    tools/split_by_time.py samples.csv --video vtest.avi --fraction 0.7 \
        --train train.csv --test test.csv

Prints the counts of samples and tracks on each side and those dropped.
Standard library only (plus ffprobe when --video is given).
"""
import argparse
import csv
import math
import os
import subprocess
import sys

STEP_FPS = 15.0
PAST, FUTURE = 10, 15


def duration_of(video):
    out = subprocess.run(
        ["ffprobe", "-v", "error", "-show_entries", "format=duration",
         "-of", "default=nw=1:nk=1", video],
        check=True, capture_output=True, text=True).stdout.strip()
    return float(out)


def write_atomic(path, header, rows):
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("samples")
    ap.add_argument("--fraction", type=float, default=0.7)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--video", help="the clip, for its duration (ffprobe)")
    src.add_argument("--duration", type=float, help="the clip's duration in seconds")
    ap.add_argument("--train", required=True)
    ap.add_argument("--test", required=True)
    a = ap.parse_args()
    if not 0.0 < a.fraction < 1.0:
        sys.exit(f"--fraction {a.fraction}: expected a number between 0 and 1")
    duration = a.duration if a.duration is not None else duration_of(a.video)
    if not (math.isfinite(duration) and duration > 0):
        sys.exit(f"duration {duration}: expected a positive number of seconds")
    mark = a.fraction * duration * STEP_FPS  # in steps
    with open(a.samples, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        sys.exit(f"{a.samples}: empty file")
    header, body = rows[0], rows[1:]
    try:
        col = header.index("step")
        tcol = header.index("track_id")
    except ValueError:
        sys.exit(f"{a.samples}: line 1: no `step` or `track_id` column")
    train, test, dropped = [], [], 0
    for n, r in enumerate(body, start=2):
        try:
            t = int(r[col])
        except (ValueError, IndexError):
            sys.exit(f"{a.samples}: line {n}: `step` is not an integer")
        if t + FUTURE < mark:
            train.append(r)
        elif t - (PAST - 1) >= mark:
            test.append(r)
        else:
            dropped += 1
    write_atomic(a.train, header, train)
    write_atomic(a.test, header, test)
    tracks = lambda rs: len({r[tcol] for r in rs})
    print(f"mark at {a.fraction * duration:.2f} s (step {mark:.2f}) of {duration:.2f} s: "
          f"train {len(train)} samples / {tracks(train)} tracks, "
          f"test {len(test)} samples / {tracks(test)} tracks, "
          f"{dropped} straddling samples dropped")


if __name__ == "__main__":
    main()
