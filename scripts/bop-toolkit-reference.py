#!/usr/bin/env python3
"""Reference values for crates/dkspose-app/tests/bop_toolkit.rs, computed with bop_toolkit_lib.

Run it outside the repository's build, in a scratch Python environment that has the BOP
toolkit (https://github.com/thodan/bop_toolkit) and numpy, scipy, imageio, pypng:

    DKSPOSE_BOP_FIXTURE_OUT=$PWD/target/bopfix cargo test -p dkspose-app --test bop_toolkit
    PYTHONPATH=PATH/TO/bop_toolkit python3 scripts/bop-toolkit-reference.py target/bopfix \
        > crates/dkspose-app/tests/data/bop_toolkit_reference.json

(the test fails on its first run when the reference is stale; the export happens before
the comparison). Everything is read by the toolkit's own loaders (inout.load_ply,
load_json, load_scene_gt, load_scene_camera, load_depth, load_bop_results); errors come
from pose_error.add/adi/mssd/mspd/vsd with misc.get_symmetry_transformations (0.01 rad),
the sphere gates of scripts/eval_calc_errors.py, the BOP19 top-n rule (n = the number of
GT instances of the object in the image), and pose_matching.match_poses per threshold for
the recalls. VSD (delta 15 mm, taus 0.05..0.5, normalised by the diameter, step cost)
takes the renders of dkspose's rasteriser that the test exports (renders/*.f32, z-depth
in metres), through a stub renderer: the toolkit's own renderer needs OpenGL. The fixture
has no scene_gt_info.json, so every GT instance is a target (visib_fract 1). The
YCB-Video AUC is PoseCNN's VOCap (not part of the toolkit) on ADD-S / ADD(S) of each GT
with its nearest same-object estimate (misses infinite), max 0.1 m.
"""

import json
import os
import sys

import numpy as np
from bop_toolkit_lib import inout, misc, pose_error, pose_matching

W, H = 640, 480
TAUS = list(np.arange(0.05, 0.51, 0.05))
THS = list(np.arange(0.05, 0.51, 0.05))
MSPD_THS = list(np.arange(5, 51, 5))
DELTA = 15.0


class StubRenderer:
    """Returns the exported dkspose renders (mm) in the order pose_error.vsd asks."""

    def __init__(self):
        self.queue = []

    def render_object(self, obj_id, R, t, fx, fy, cx, cy):
        return {"depth": self.queue.pop(0)}


def load_render(path):
    d = np.fromfile(path, dtype="<f4").reshape(H, W)
    return d.astype(np.float64) * 1000.0


def vocap(dists, max_d=0.1):
    d = np.array(dists, dtype=np.float64)
    d[~(d <= max_d)] = np.inf
    d = np.sort(d)
    n = len(d)
    acc = np.cumsum(np.ones(n)) / n
    rec = d[np.isfinite(d)]
    if len(rec) == 0:
        return 0.0
    prec = acc[: len(rec)]
    mrec = np.concatenate(([0.0], rec, [max_d]))
    mpre = np.concatenate(([0.0], prec, [prec[-1]]))
    for i in range(1, len(mpre)):
        mpre[i] = max(mpre[i], mpre[i - 1])
    i = np.where(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) * 100.0 / max_d)


def main(root):
    ds = os.path.join(root, "ds")
    infos = inout.load_json(os.path.join(ds, "models", "models_info.json"), keys_to_int=True)
    pts = {
        i: inout.load_ply(os.path.join(ds, "models", "obj_{:06d}.ply".format(i)))["pts"]
        for i in infos
    }
    syms = {i: misc.get_symmetry_transformations(infos[i], 0.01) for i in infos}
    scene = os.path.join(ds, "test", "000001")
    scene_gt = inout.load_scene_gt(os.path.join(scene, "scene_gt.json"))
    scene_cam = inout.load_scene_camera(os.path.join(scene, "scene_camera.json"))
    ests = inout.load_bop_results(os.path.join(root, "results.csv"))
    for i, e in enumerate(ests):
        e["row"] = i
    renderer = StubRenderer()

    cases = []
    # Per (im, obj): the pairs' errors, for matching and recall.
    errs = {}
    n_targets = 0
    auc_adds, auc_add_s = [], []
    for im_id, gts in sorted(scene_gt.items()):
        K = scene_cam[im_id]["cam_K"]
        depth = inout.load_depth(os.path.join(scene, "depth", "{:06d}.png".format(im_id)))
        depth *= scene_cam[im_id]["depth_scale"]
        n_targets += len(gts)
        for obj_id in sorted({g["obj_id"] for g in gts}):
            n_gt = sum(g["obj_id"] == obj_id for g in gts)
            mine = [e for e in ests if e["im_id"] == im_id and e["obj_id"] == obj_id]
            mine = sorted(mine, key=lambda e: e["score"], reverse=True)[:n_gt]
            diam = infos[obj_id]["diameter"]
            entries = []
            for e in mine:
                R_e, t_e = e["R"], e["t"]
                errors = {}
                for gt_id, g in enumerate(gts):
                    if g["obj_id"] != obj_id:
                        continue
                    R_g, t_g = g["cam_R_m2c"], g["cam_t_m2c"]
                    p = pts[obj_id]
                    add = pose_error.add(R_e, t_e, R_g, t_g, p)
                    adi = pose_error.adi(R_e, t_e, R_g, t_g, p)
                    overlap = np.linalg.norm(t_e - t_g) < diam
                    mssd = pose_error.mssd(R_e, t_e, R_g, t_g, p, syms[obj_id]) if overlap else np.inf
                    mspd = pose_error.mspd(R_e, t_e, R_g, t_g, K, p, syms[obj_id])
                    if not misc.overlapping_sphere_projections(0.5 * diam, t_e.squeeze(), t_g.squeeze()):
                        vsd = [1.0] * len(TAUS)
                    else:
                        renderer.queue = [
                            load_render(os.path.join(root, "renders", "est_{}.f32".format(e["row"]))),
                            load_render(os.path.join(root, "renders", "gt_1_{}_{}.f32".format(im_id, gt_id))),
                        ]
                        vsd = pose_error.vsd(
                            R_e, t_e, R_g, t_g, depth, K, DELTA, TAUS, True, diam, renderer, obj_id, "step"
                        )
                    errors[gt_id] = {"mssd": mssd, "mspd": mspd, "vsd": vsd, "add": add, "adi": adi}
                    cases.append(
                        {
                            "im_id": im_id,
                            "gt_id": gt_id,
                            "obj_id": obj_id,
                            "score": e["score"],
                            "add": add,
                            "adi": adi,
                            "mssd": "inf" if np.isinf(mssd) else mssd,
                            "mspd": mspd,
                            "vsd": list(map(float, vsd)),
                        }
                    )
                entries.append({"est_id": e["row"], "score": e["score"], "errors": errors, "t": t_e})
            errs[(im_id, obj_id)] = (entries, diam)
            # AUC: each GT with its nearest-translation estimate, greedily.
            pairs = sorted(
                (np.linalg.norm(en["t"] - gts[gid]["cam_t_m2c"]), gid, k)
                for k, en in enumerate(entries)
                for gid in en["errors"]
            )
            used_g, used_e, best = set(), set(), {}
            for _, gid, k in pairs:
                if gid not in used_g and k not in used_e:
                    used_g.add(gid)
                    used_e.add(k)
                    best[gid] = entries[k]["errors"][gid]
            symmetric = bool(infos[obj_id].get("symmetries_continuous") or infos[obj_id].get("symmetries_discrete"))
            for gid, g in enumerate(gts):
                if g["obj_id"] != obj_id:
                    continue
                b = best.get(gid)
                adds = b["adi"] / 1000.0 if b else np.inf
                addx = (b["adi"] if symmetric else b["add"]) / 1000.0 if b else np.inf
                auc_adds.append(adds)
                auc_add_s.append(addx)

    def recall(kind, th, tau_i=None):
        tp = 0
        for (im_id, obj_id), (entries, diam) in errs.items():
            es = []
            for en in entries:
                e = {}
                for gid, v in en["errors"].items():
                    x = v[kind][tau_i] if kind == "vsd" else v[kind]
                    e[gid] = [x]
                es.append({"est_id": en["est_id"], "score": en["score"], "errors": e,
                           "gt_visib_fracts": {g: 1.0 for g in e}})
            if kind == "mssd":
                thr = th * diam
            elif kind == "mspd":
                thr = th * W / 640.0
            else:
                thr = th
            tp += len(pose_matching.match_poses(es, [thr]))
        return tp / float(n_targets)

    ar_vsd = float(np.mean([recall("vsd", th, ti) for ti in range(len(TAUS)) for th in THS]))
    ar_mssd = float(np.mean([recall("mssd", th) for th in THS]))
    ar_mspd = float(np.mean([recall("mspd", th) for th in MSPD_THS]))
    out = {
        "about": __doc__.strip().splitlines()[0],
        "units": {"add/adi/mssd": "mm", "mspd": "px", "vsd": "fraction", "summary": "percent"},
        "cases": cases,
        "summary": {
            "n_targets": n_targets,
            "ar_vsd": 100.0 * ar_vsd,
            "ar_mssd": 100.0 * ar_mssd,
            "ar_mspd": 100.0 * ar_mspd,
            "ar": 100.0 * (ar_vsd + ar_mssd + ar_mspd) / 3.0,
            "auc_adds": vocap(auc_adds),
            "auc_add_s": vocap(auc_add_s),
        },
    }
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main(sys.argv[1])
