"""Which obstacle boxes of two sessions of one cell disagree, by how much, and of what kind (#20).

    PYTHONPATH=. python bench/eval_obstacle_agreement.py DIR_A DIR_B SIM_A

DIR_A, DIR_B: two results of `bench/eval_reference.py --pair ...` (obstacles.json in the reference
frame); SIM_A: the first session's simulation (truth/reference.json moves the boxes into the
simulator's world, z up; truth/obstacles.json names the true object under each box). The boxes are
matched one to one (Hungarian, on the corner distance, as eval_reference.box_agreement does); every
sample of the union surfaces (2 cm) farther than 3 mm from the other union is charged to the box of
its own set nearest to it. Per matched pair: the angle between them, the six face offsets of B's box
in A's box frame (mm, + = outward of A), and the samples charged. Each pair falls in one class:
- edge: the same decomposition (angle < 0.5 deg, every face within 10 mm): the faces follow the maps;
- yaw: the boxes are turned against each other (a yaw drawn from the piece's noise);
- cut: the same yaw, a face more than 10 mm away (a height cut, a footprint cover, a trim decided
  otherwise);
- fragment: a cover or small box on either side (strays, pieces of a broken-up surface);
- unmatched: a box of the larger set left over.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from bench.eval_reference import _corner_distance, union_sdf, union_surface


def _boxes_world(result: Path, T_world_ref: np.ndarray) -> list[dict]:
    boxes = json.loads((result / "obstacles.json").read_text())["boxes"]
    return [{**b, "T_world_box": (T_world_ref @ np.asarray(b["T_world_box"])).tolist()} for b in boxes]


def _truth_parts(sim: Path) -> list[tuple[str, dict]]:
    """(object name, box) of every true part, cylinders as their bounding boxes."""
    out = []
    for o in json.loads((sim / "truth" / "obstacles.json").read_text())["obstacles"]:
        for p in o["parts"]:
            T = np.asarray(p["T_world_part"], float)
            size = p.get("size") or [2 * p.get("radius", 0.0)] * 2 + [p.get("length", p.get("height", 0.0))]
            out.append((o["name"], {"T_world_box": T.tolist(), "size": list(size)}))
    return out


def truth_label(box: dict, parts: list[tuple[str, dict]]) -> str:
    """The true object whose parts lie nearest to the box's surface samples on average."""
    s = union_surface([box], 0.05)
    best: dict[str, float] = {}
    for name, part in parts:
        best[name] = min(best.get(name, np.inf), float(np.abs(union_sdf(s, [part])).mean()))
    return min(best, key=best.get)


def face_offsets(a: dict, b: dict) -> tuple[float, np.ndarray]:
    """Box b in box a's frame: the largest angle (deg) between their axes and the offsets (6,) (mm)
    of b's faces from a's (-x, -y, -z, +x, +y, +z; + = outward of a)."""
    Ta, Tb = np.asarray(a["T_world_box"], float), np.asarray(b["T_world_box"], float)
    R = Ta[:3, :3].T @ Tb[:3, :3]
    hb, ha = np.abs(R) @ (0.5 * np.asarray(b["size"])), 0.5 * np.asarray(a["size"])
    c = Ta[:3, :3].T @ (Tb[:3, 3] - Ta[:3, 3])
    angle = float(np.degrees(np.arccos(np.clip(np.abs(R).max(axis=0).min(), -1.0, 1.0))))
    return angle, 1000 * np.concatenate([hb - c - ha, c + hb - ha])


def pair_class(a: dict, b: dict, angle: float, faces: np.ndarray) -> str:
    if any(x["name"].startswith(("cover", "small")) for x in (a, b)):
        return "fragment"
    if angle >= 0.5:
        return "yaw"
    return "edge" if np.abs(faces).max() <= 10.0 else "cut"


def _charged(A: list[dict], B: list[dict], step: float, tol_mm: float):
    """Per box of A and of B: (samples of its own union surface charged to it, of them farther than
    tol_mm from the other union); and the share of all samples within tol_mm."""
    out, within, total = [], 0, 0
    for own, other in ((A, B), (B, A)):
        s = union_surface(own, step)
        far = 1000 * np.abs(union_sdf(s, other)) > tol_mm
        owner = np.array([np.abs(union_sdf(s, [b])) for b in own]).argmin(axis=0)
        out.append((np.bincount(owner, minlength=len(own)), np.bincount(owner[far], minlength=len(own))))
        within += int((~far).sum())
        total += len(s)
    return out, within / max(total, 1)


def agreement_by_box(a: Path, b: Path, sim: Path, tol_mm: float = 3.0, step: float = 0.02) -> dict:
    """The per-box table and the share of far samples per class (see the module's docstring)."""
    from scipy.optimize import linear_sum_assignment

    T_world_ref = np.asarray(json.loads((sim / "truth" / "reference.json").read_text())["T_world_reference"])
    A, B = _boxes_world(a, T_world_ref), _boxes_world(b, T_world_ref)
    parts = _truth_parts(sim)
    ia, ib = linear_sum_assignment(np.array([[_corner_distance(x, y) for y in B] for x in A]))
    ((own_a, far_a), (own_b, far_b)), share = _charged(A, B, step, tol_mm)
    n_far = int(far_a.sum() + far_b.sum())
    rows = []
    for i, j in zip(ia, ib):
        angle, faces = face_offsets(A[i], B[j])
        rows.append({"a": A[i]["name"], "b": B[j]["name"], "truth": truth_label(A[i], parts),
                     "size_a": np.round(A[i]["size"], 3).tolist(), "angle_deg": round(angle, 2),
                     "faces_mm": np.round(faces, 1).tolist(), "class": pair_class(A[i], B[j], angle, faces),
                     "far": int(far_a[i] + far_b[j]), "samples": int(own_a[i] + own_b[j])})
    for side, boxes, idx, far, own in (("a", A, ia, far_a, own_a), ("b", B, ib, far_b, own_b)):
        for k in sorted(set(range(len(boxes))) - set(idx)):
            rows.append({side: boxes[k]["name"], "truth": truth_label(boxes[k], parts), "class": "unmatched",
                         "size_a": np.round(boxes[k]["size"], 3).tolist(), "far": int(far[k]), "samples": int(own[k])})
    rows.sort(key=lambda r: -r["far"])
    classes: dict[str, float] = {}
    for r in rows:
        r["share_of_far"] = round(r["far"] / max(n_far, 1), 4)
        classes[r["class"]] = classes.get(r["class"], 0.0) + r["share_of_far"]
    return {"boxes": [len(A), len(B)], f"union_within_{tol_mm:g}mm": share, "far_samples": n_far,
            "far_share_by_class": classes, "pairs": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("sim", type=Path)
    ap.add_argument("--json", type=Path, help="write the table here too")
    args = ap.parse_args()
    out = agreement_by_box(args.a, args.b, args.sim)
    print(f"boxes {out['boxes']}, union within 3 mm {out['union_within_3mm']:.4f}, far samples {out['far_samples']}")
    print("far share by class:", {k: round(v, 3) for k, v in sorted(out["far_share_by_class"].items(), key=lambda kv: -kv[1])})
    for r in out["pairs"]:
        print(f"{r.get('a', '-'):>10} {r.get('b', '-'):>10} {r['truth']:>12} {r['class']:>9} {r['share_of_far']:6.3f} "
              f"{r['far']:5d}/{r['samples']:<6d} size {r['size_a']} angle {r.get('angle_deg', '-')} faces {r.get('faces_mm', '-')}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
