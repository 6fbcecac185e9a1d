"""What `kinfuse inspect` shows of surfaces: a surfaces file (with the sensors), and a fused
file's people against surfaces (pointing episodes, dwell, time per zone), as plain dicts; and
the pictures (matplotlib, imported when drawing)."""

from __future__ import annotations

import numpy as np

from kinfuse.surfaces.fields import ZONES, SurfaceFields
from kinfuse.surfaces.model import Surface, read_surfaces

BATCH = 64


def is_surfaces_file(path) -> bool:
    """Whether path is a JSON file that says it is a surfaces file (read no further)."""
    import orjson

    from kinfuse.surfaces.model import MAX_BYTES

    try:
        with open(path, "rb") as f:
            data = f.read(MAX_BYTES + 1)
        return len(data) <= MAX_BYTES and orjson.loads(data).get("kinfuse") == "surfaces"
    except (OSError, orjson.JSONDecodeError, AttributeError):
        return False


def summarize_surfaces(path, extrinsics=None) -> dict:
    """Per surface its size, pixels, centre and facing; with extrinsics, per sensor how far it
    is from the surface's centre, whether it is in front, and its angle to the normal."""
    surfaces = read_surfaces(path)
    out = {"path": str(path), "kind": "surfaces", "surfaces": {}}
    for sid, s in surfaces.items():
        centre = s.origin_mm + s.u * s.width_mm / 2 + s.v * s.height_mm / 2
        entry = {"size_mm": [round(s.width_mm, 1), round(s.height_mm, 1)],
                 "pixels": list(s.pixels), "mm_per_px": round(s.width_mm / s.pixels[0], 4),
                 "centre_mm": np.round(centre, 1).tolist(),
                 "facing": np.round(s.normal, 3).tolist()}
        if extrinsics is not None:
            sensors = {}
            for name, T in extrinsics.sensor_to_world.items():
                d = T[:3, 3] - centre
                axis = T[:3, 2]
                sensors[name] = {"distance_mm": round(float(np.linalg.norm(d)), 0),
                                 "in_front": bool(d @ s.normal > 0),
                                 "view_angle_deg": round(float(np.degrees(np.arccos(np.clip(
                                     -axis @ s.normal, -1, 1)))), 1)}
            entry["sensors"] = sensors
        out["surfaces"][sid] = entry
    return out


def _frames(fused_path):
    from kinfuse.io.fused import FusedReader

    with FusedReader(fused_path) as r:
        js = r.info.joint_set
        batch = []
        for f in r:
            batch.append(f)
            if len(batch) == BATCH:
                yield js, batch
                batch = []
        if batch:
            yield js, batch


def person_report(fused_path, surfaces: dict[str, Surface]) -> dict:
    """Per person: frames, pointing episodes (start/end s, surface, hand, median px), seconds
    looking at each surface, seconds in each zone of each surface; and the hits for the
    pictures (pointing and looking px per surface, zones over time)."""
    fields = None
    people: dict[int, dict] = {}
    hits = {sid: {"pointing": [], "looking": []} for sid in surfaces}
    t0 = None
    last_t = None
    dt = 1 / 30
    for js, batch in _frames(fused_path):
        if fields is None:
            fields = SurfaceFields(surfaces, js)
        results = fields.steps([(f.timestamp_usec, f.ids, f.positions_mm, f.confidence)
                                for f in batch])
        for f, (extra, events) in zip(batch, results, strict=True):
            t0 = f.timestamp_usec if t0 is None else t0
            if last_t is not None and f.timestamp_usec > last_t:
                dt = min((f.timestamp_usec - last_t) / 1e6, 0.5)
            last_t = f.timestamp_usec
            ts = (f.timestamp_usec - t0) / 1e6
            for pid, e in zip(f.ids.tolist(), extra, strict=True):
                p = people.setdefault(pid, {"frames": 0, "first_s": ts, "last_s": ts,
                                            "pointing": [], "looking_s": {},
                                            "zone_s": {}, "zones": []})
                p["frames"] += 1
                p["last_s"] = ts
                pt, lk = e["pointing"], e["looking"]
                if pt is not None and pt["px"] is not None:
                    hits[pt["surface"]]["pointing"].append(pt["px"])
                if lk is not None:
                    hits[lk["surface"]]["looking"].append(lk["px"])
                    p["looking_s"][lk["surface"]] = p["looking_s"].get(lk["surface"], 0) + dt
                for sid, z in e["zone"].items():
                    key = f"{sid}:{z}"
                    p["zone_s"][key] = p["zone_s"].get(key, 0) + dt
                first = next(iter(e["zone"].values()), None)
                p["zones"].append((ts, ZONES.index(first) if first else -1))
            for ev in events:
                if ev["event"] == "pointing_end" and ev["id"] in people:
                    people[ev["id"]]["pointing"].append(
                        {"end_s": round((ev["timestamp_usec"] - t0) / 1e6, 2),
                         "seconds": ev["seconds"], "surface": ev["surface"],
                         "hand": ev["hand"], "px": ev["px"]})
    if fields is not None and last_t is not None:
        for ev in fields.finish(last_t):
            if ev["event"] == "pointing_end" and ev["id"] in people:
                people[ev["id"]]["pointing"].append(
                    {"end_s": round((ev["timestamp_usec"] - t0) / 1e6, 2),
                     "seconds": ev["seconds"], "surface": ev["surface"], "hand": ev["hand"],
                     "px": ev["px"]})
    for p in people.values():
        p["looking_s"] = {k: round(v, 2) for k, v in p["looking_s"].items()}
        p["zone_s"] = {k: round(v, 2) for k, v in p["zone_s"].items()}
    people = {str(k): v for k, v in people.items()}  # JSON keys
    return {"path": str(fused_path), "kind": "surfaces_report", "people": people, "hits": hits,
            "surfaces": {sid: {"pixels": list(s.pixels), "size_mm": [s.width_mm, s.height_mm]}
                         for sid, s in surfaces.items()}}


def plot_report(report: dict, out_png) -> str:
    """Per surface a heatmap of pointing and looking hits in its own aspect, and every
    person's zone (of the first surface) over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kinfuse.io.output import Output

    surfaces = report["surfaces"]
    n = len(surfaces)
    fig, axes = plt.subplots(n + 1, 2, figsize=(11, 3.6 * (n + 1)), squeeze=False)
    for row, (sid, s) in enumerate(surfaces.items()):
        w, h = s["pixels"]
        for col, kind in enumerate(("pointing", "looking")):
            ax = axes[row][col]
            pts = np.array(report["hits"][sid][kind]).reshape(-1, 2)
            bins = (48, max(4, int(round(48 * s["size_mm"][1] / s["size_mm"][0]))))
            hist, _, _ = np.histogram2d(pts[:, 0], pts[:, 1], bins=bins, range=[[0, w], [0, h]])
            ax.imshow(hist.T, origin="upper", extent=(0, w, h, 0), cmap="magma",
                      aspect="equal" if abs(w / h - s["size_mm"][0] / s["size_mm"][1]) < 0.01
                      else (s["size_mm"][1] / s["size_mm"][0]) * (w / h))
            ax.set_title(f"{sid}: {kind} hits ({len(pts)} frames)")
            ax.set_xlabel("u px")
            ax.set_ylabel("v px")
    ax = axes[n][0]
    first = next(iter(surfaces), "")
    for pid, p in report["people"].items():
        z = np.array(p["zones"]).reshape(-1, 2)
        ax.step(z[:, 0], z[:, 1], where="post", label=f"person {pid}")
    ax.set_yticks(range(len(ZONES)), ZONES)
    ax.set_xlabel("s")
    ax.set_title(f"zone of {first} over time")
    if report["people"]:
        ax.legend(fontsize=8)
    axes[n][1].axis("off")
    fig.tight_layout()
    with Output(out_png) as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)
    return str(out_png)


def plot_surfaces(summary: dict, surfaces: dict[str, Surface], extrinsics, out_png) -> str:
    """A view from above (down: the surfaces' own v axes, mean; no world axis assumed) of the
    surfaces as segments with their facing, and the sensors with their viewing direction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kinfuse.io.output import Output

    down = np.mean([s.v for s in surfaces.values()], axis=0)
    down /= np.linalg.norm(down)
    a = np.cross(down, [1.0, 0, 0] if abs(down[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(a, down)

    def xy(p):
        p = np.asarray(p, float)
        return np.array([p @ a, p @ b]) / 1000.0

    fig, ax = plt.subplots(figsize=(7, 7))
    for sid, s in surfaces.items():
        tl, tr = xy(s.origin_mm), xy(s.origin_mm + s.u * s.width_mm)
        ax.plot([tl[0], tr[0]], [tl[1], tr[1]], lw=4, label=sid)
        mid = (tl + tr) / 2
        f = xy(s.normal) - xy(np.zeros(3))
        ax.arrow(mid[0], mid[1], 0.4 * f[0], 0.4 * f[1], head_width=0.08)
    if extrinsics is not None:
        for name, T in extrinsics.sensor_to_world.items():
            p = xy(T[:3, 3])
            d = xy(T[:3, 3] + 600 * T[:3, 2]) - p
            ax.plot(*p, "ks")
            ax.arrow(p[0], p[1], d[0], d[1], head_width=0.06, color="k")
            ax.annotate(name, p, textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("m")
    ax.set_ylabel("m")
    ax.set_title("surfaces and sensors, seen from above")
    ax.legend(fontsize=8)
    with Output(out_png) as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)
    return str(out_png)
