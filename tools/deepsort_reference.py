#!/usr/bin/env python3
"""A small re-implementation of the reference DeepSORT application
(nwojke/deep_sort: deep_sort_app.py with its tracker), for comparing `dtp track`
with it on identical detections. Written for this project from the published
algorithm; numpy + scipy only (scipy's linear_sum_assignment is the solver the
reference uses, so its tie-breaking is the reference's).

No re-identification network is run: every detection gets the same appearance
vector, so the cosine distance is 0 for every pair and the matching cascade
keeps only the Mahalanobis gate; ties are broken by the solver's order. This is
"DeepSORT without appearance features".

    tools/deepsort_reference.py det.txt tracks.txt [--max-age 30] [--n-init 3]
        [--min-confidence 0.8] [--max-iou-distance 0.7]
"""
import argparse

import numpy as np
from scipy.optimize import linear_sum_assignment

CHI2_95_4DOF = 9.4877
W_POS, W_VEL = 1.0 / 20, 1.0 / 160
GATED = 1e5


class Kalman:
    """Constant velocity on (cx, cy, a, h), one step per frame."""

    F = np.eye(8) + np.eye(8, k=4)
    H = np.eye(4, 8)

    @staticmethod
    def start(z):
        h = z[3]
        sd = np.array([2 * W_POS * h, 2 * W_POS * h, 1e-2, 2 * W_POS * h,
                       10 * W_VEL * h, 10 * W_VEL * h, 1e-5, 10 * W_VEL * h])
        return np.r_[z, np.zeros(4)], np.diag(sd ** 2)

    @classmethod
    def predict(cls, x, P):
        h = x[3]
        q = np.array([W_POS * h, W_POS * h, 1e-2, W_POS * h,
                      W_VEL * h, W_VEL * h, 1e-5, W_VEL * h]) ** 2
        return cls.F @ x, cls.F @ P @ cls.F.T + np.diag(q)

    @classmethod
    def measure(cls, x, P):
        h = x[3]
        r = np.array([W_POS * h, W_POS * h, 1e-1, W_POS * h]) ** 2
        return cls.H @ x, cls.H @ P @ cls.H.T + np.diag(r)

    @classmethod
    def correct(cls, x, P, z):
        zm, S = cls.measure(x, P)
        K = np.linalg.solve(S, (P @ cls.H.T).T).T  # S symmetric
        x = x + K @ (z - zm)
        P = P - K @ S @ K.T
        return x, P

    @classmethod
    def mahalanobis2(cls, x, P, zs):
        zm, S = cls.measure(x, P)
        L = np.linalg.cholesky(S)
        d = np.linalg.solve(L, (zs - zm).T)
        return (d * d).sum(axis=0)


def xyah(b):
    return np.array([b[0] + b[2] / 2, b[1] + b[3] / 2, b[2] / b[3], b[3]])


def tlwh(x):
    w = x[2] * x[3]
    return np.array([x[0] - w / 2, x[1] - x[3] / 2, w, x[3]])


def iou(a, bs):
    x1 = np.maximum(a[0], bs[:, 0])
    y1 = np.maximum(a[1], bs[:, 1])
    x2 = np.minimum(a[0] + a[2], bs[:, 0] + bs[:, 2])
    y2 = np.minimum(a[1] + a[3], bs[:, 1] + bs[:, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    return inter / (a[2] * a[3] + bs[:, 2] * bs[:, 3] - inter)


class Track:
    def __init__(self, tid, z):
        self.id, self.hits, self.age, self.missed = tid, 1, 1, 0
        self.x, self.P = Kalman.start(z)
        self.confirmed, self.deleted = False, False


def assign(cost_fn, limit, rows, cols):
    """The reference's min_cost_matching: clip above `limit`, solve, reject."""
    if not rows or not cols:
        return [], list(rows), list(cols)
    c = cost_fn(rows, cols)
    c[c > limit] = limit + 1e-5
    r, k = linear_sum_assignment(c)
    matches = [(rows[i], cols[j]) for i, j in zip(r, k) if c[i, j] <= limit]
    mt = {m[0] for m in matches}
    md = {m[1] for m in matches}
    return matches, [t for t in rows if t not in mt], [d for d in cols if d not in md]


class DeepSort:
    def __init__(self, max_age, n_init, max_iou_distance):
        self.max_age, self.n_init, self.max_iou = max_age, n_init, max_iou_distance
        self.tracks, self.next_id = [], 1

    def step(self, boxes):
        for t in self.tracks:
            t.x, t.P = Kalman.predict(t.x, t.P)
            t.age += 1
            t.missed += 1
        zs = np.array([xyah(b) for b in boxes]).reshape(-1, 4)
        T = self.tracks

        def gated(rows, cols):
            # Appearance distance 0 for every pair (identical features), gated.
            c = np.zeros((len(rows), len(cols)))
            for i, ti in enumerate(rows):
                m = Kalman.mahalanobis2(T[ti].x, T[ti].P, zs[cols])
                c[i, m > CHI2_95_4DOF] = GATED
            return c

        def iou_cost(rows, cols):
            c = np.zeros((len(rows), len(cols)))
            for i, ti in enumerate(rows):
                if T[ti].missed > 1:
                    c[i, :] = GATED
                else:
                    c[i, :] = 1 - iou(tlwh(T[ti].x), boxes[cols])
            return c

        confirmed = [i for i, t in enumerate(T) if t.confirmed]
        tentative = [i for i, t in enumerate(T) if not t.confirmed]
        free = list(range(len(boxes)))
        matches = []
        for level in range(1, self.max_age + 1):
            if not free:
                break
            rows = [i for i in confirmed if T[i].missed == level]
            if rows:
                m, _, free = assign(gated, 0.2, rows, free)  # max cosine distance
                matches += m
        done = {m[0] for m in matches}
        left = [i for i in confirmed if i not in done]
        cand = tentative + [i for i in left if T[i].missed == 1]
        lost = [i for i in left if T[i].missed != 1]
        m, unmatched, free = assign(iou_cost, self.max_iou, cand, free)
        matches += m
        for ti, di in matches:
            t = T[ti]
            t.x, t.P = Kalman.correct(t.x, t.P, zs[di])
            t.hits += 1
            t.missed = 0
            if not t.confirmed and t.hits >= self.n_init:
                t.confirmed = True
        for ti in set(lost + unmatched):
            t = T[ti]
            if not t.confirmed or t.missed > self.max_age:
                t.deleted = True
        for di in free:
            self.tracks.append(Track(self.next_id, zs[di]))
            self.next_id += 1
        self.tracks = [t for t in self.tracks if not t.deleted]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("detections")
    ap.add_argument("output")
    ap.add_argument("--max-age", type=int, default=30)
    ap.add_argument("--n-init", type=int, default=3)
    ap.add_argument("--min-confidence", type=float, default=0.8)
    ap.add_argument("--max-iou-distance", type=float, default=0.7)
    a = ap.parse_args()
    with open(a.detections) as fh:
        text = fh.read()
    det = np.loadtxt(text.splitlines(), delimiter=",", ndmin=2) if text.strip() else np.zeros((0, 10))
    tracker = DeepSort(a.max_age, a.n_init, a.max_iou_distance)
    out = []
    if len(det):
        frames = det[:, 0].astype(np.int64)
        for f in range(frames.min(), frames.max() + 1):
            rows = det[(frames == f) & (det[:, 6] >= a.min_confidence)]
            tracker.step(rows[:, 2:6].copy())
            for t in tracker.tracks:
                if t.confirmed and t.missed <= 1:
                    b = tlwh(t.x)
                    out.append(f"{f},{t.id},{b[0]:.2f},{b[1]:.2f},{b[2]:.2f},{b[3]:.2f},1,-1,-1,-1")
    with open(a.output, "w") as fh:
        fh.write("\n".join(out) + ("\n" if out else ""))


if __name__ == "__main__":
    main()
