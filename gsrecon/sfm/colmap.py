"""``gsrecon sfm``: SIFT features, matching and incremental mapping with pycolmap, then
georeferencing by the 7-parameter similarity (the one solver of :mod:`gsrecon.core.similarity`)
from ground control points (``gcp_list.txt``, :mod:`gsrecon.sfm.gcp`) when there are at least three,
else from known camera centres: ``cameras.json`` beside the images (the synthetic town), or the photos'
own EXIF/XMP GPS, projected to the UTM zone of the site (or ``crs``). ``sfm.json`` records the CRS and
how the model was placed; a model nothing placed carries :data:`~gsrecon.core.crs.SFM_ARBITRARY`, which
the metric stages refuse.

The camera: photos are self-calibrated with COLMAP's ``OPENCV`` model (focal length, radial k1, k2 and
tangential p1, p2; ``camera_model: auto``), as real lenses need. In a nadir block an unmodelled distortion
does not show in the reprojection errors: bundle adjustment bends the surface instead (a bowl or a dome
of decimetres to metres across the site). A camera with distortion is then undistorted
(``pycolmap.undistort_images``): ``sparse/`` and ``images/`` become the pinhole model and images every
later stage reads (the splatting is pinhole), and ``sparse_distorted/`` keeps the model of the photos as
taken. With ``cameras.json`` (known intrinsics, the synthetic town) the camera is ``PINHOLE``.

Outputs in ``out/``: ``sparse/`` (COLMAP binary model: cameras, images with their 2D keypoints
and the 3D point each observes, points), ``points.ply`` (sparse points, colour, reprojection
error, track length), ``sfm.json`` (summary, georeferencing residuals, other models), and for a
camera with distortion ``images/`` and ``sparse_distorted/``. The folder is written to a temporary
sibling and renamed at the end, so a failed run leaves nothing behind.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pathlib
import shutil
import tempfile
import time
from typing import Literal

import numpy as np

from gsrecon.core.crs import SFM_ARBITRARY, crs_label, crs_text, parse_crs, utm_crs
from gsrecon.core.errors import ConfigError, GsreconError, InputDataError
from gsrecon.core.io.atomic import read_json, write_json
from gsrecon.core.io.clouds import PointCloud, write_ply
from gsrecon.core.io.gcps import GCP_FILE, gcp_crs, read_gcp_list
from gsrecon.core.io.photos import Photo, read_photo
from gsrecon.core.runtime import num_threads
from gsrecon.core.similarity import solve_similarity
from gsrecon.sfm.camera import PINHOLE_MODELS, camera_model, camera_params, undistort
from gsrecon.sfm.gcp import gcp_similarity, triangulate_gcps

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")


class SfmError(GsreconError):
    """Structure from motion failed (too few images registered, no model)."""


@dataclasses.dataclass(frozen=True)
class SfmConfig:
    # auto: OPENCV (self-calibrated distortion, then undistorted images) for photos, PINHOLE with cameras.json
    camera_model: Literal["auto", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "OPENCV"] = "auto"
    max_image_size_px: int = 1600          # SIFT works on images down-sampled to this size
    max_features: int = 8192
    matcher: Literal["auto", "exhaustive", "sequential"] = "auto"
    exhaustive_max_images: int = 120       # auto: exhaustive up to this many images, sequential above
    sequential_overlap: int = 15
    verify_max_trials: int = 10000         # RANSAC trials per image pair in the geometric verification
                                           # (COLMAP's default); a pair that does not overlap runs them all
    min_registered_ratio: float = 0.5      # fewer registered images is an error
    georeference: bool = True              # use control points, else known camera centres (cameras.json, EXIF GPS)
    gps: bool = True                       # use the photos' EXIF/XMP GPS as camera centres (without cameras.json)
    crs: str = ""                          # projected CRS for GPS positions ("EPSG:32632"); "" = UTM zone of the site
    gcps: bool = True                      # use IMAGES/../gcp_list.txt (or the --gcps file) when present
    gcp_max_error_px: float = 4.0          # a control point's observations must agree to this (pixels)
    use_known_intrinsics: bool = True      # fix K from cameras.json when present
    refine_focal: Literal["auto", "yes", "no"] = "auto"  # auto: keep the EXIF focal fixed for a nadir block
    nadir_max_tilt_deg: float = 10.0       # auto: a block is nadir when every gimbal pitch is this close to -90
    known_poses: bool = False              # skip mapping: triangulate from the poses in cameras.json
    seed: int = 0

    def __post_init__(self):
        if self.verify_max_trials < 1:
            raise ConfigError(f"sfm.verify_max_trials must be at least 1, got {self.verify_max_trials}")


@dataclasses.dataclass
class SfmResult:
    out: pathlib.Path
    n_images: int
    n_registered: int
    n_points: int
    georeferenced: bool
    georef_rmse_m: float | None
    other_models: list[int]
    timings_s: dict
    georef_method: str | None = None       # "gcp", "camera_centres", "known_poses" or None
    gcp_check_rmse_m: float | None = None  # control points left out of the fit one at a time
    crs: str | None = None                 # the model's CRS (crs_text)
    centres_from: str | None = None        # "cameras.json" or "exif_gps" where camera centres were used
    skipped_images: dict = dataclasses.field(default_factory=dict)  # name -> why it was left out

    def summary(self) -> dict:
        d = dataclasses.asdict(self)
        d["out"] = str(self.out)
        return d


def list_images(folder: pathlib.Path) -> list[pathlib.Path]:
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise InputDataError(f"{folder}: image folder not found")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def check_images(paths: list[pathlib.Path], folder: pathlib.Path) -> tuple[int, int, list[Photo], dict]:
    """Decode every image (with its EXIF/XMP); an unreadable one is left out, loudly. At least 3 must remain,
    all of one size. Returns (width, height, photos, {name: why left out})."""
    photos, skipped = [], {}
    for p in paths:
        try:
            photos.append(read_photo(p))
        except InputDataError as e:
            log.warning("%s; left out of SfM", e)
            skipped[p.name] = str(e)
    if len(photos) < 3:
        raise InputDataError(f"{folder}: SfM needs at least 3 readable images, found {len(photos)}"
                             + (f" ({len(skipped)} unreadable)" if skipped else ""))
    sizes: dict = {}
    for ph in photos:
        sizes.setdefault((ph.width, ph.height), []).append(ph.name)
    if len(sizes) > 1:
        desc = "; ".join(f"{w}x{h}: {names[0]}" + (f" and {len(names) - 1} more" if len(names) > 1 else "")
                         for (w, h), names in sizes.items())
        raise InputDataError(f"{folder}: images of mixed sizes ({desc}); one camera size per run")
    turned = [ph.name for ph in photos if ph.orientation != 1]
    if turned:
        log.warning("%d image(s) carry an EXIF orientation other than 1 (%s ...): SfM uses the pixels as stored",
                    len(turned), turned[0])
    return (*next(iter(sizes)), photos, skipped)


def gps_centres(photos: list[Photo], crs=None) -> tuple[dict, object]:
    """The photos' GPS positions as camera centres ``{name: [x, y, z]}`` in ``crs`` (default: the UTM zone
    of their median position), heights as the GPS recorded them; and that CRS."""
    from pyproj import Transformer

    located = [ph for ph in photos if ph.has_gps]
    if not located:
        return {}, None
    lon = np.array([ph.lon_deg for ph in located])
    lat = np.array([ph.lat_deg for ph in located])
    target = parse_crs(crs, "crs") if crs else utm_crs(float(np.median(lon)), float(np.median(lat)))
    if target.is_geographic:
        raise InputDataError(f"crs: {crs_label(target)} is geographic (degrees); give a projected CRS in metres")
    x, y = Transformer.from_crs("EPSG:4326", target, always_xy=True).transform(lon, lat)
    return {ph.name: [float(a), float(b), float(ph.alt_m)] for ph, a, b in zip(located, x, y)}, target


def _known_cameras(images_dir: pathlib.Path, cameras_json: pathlib.Path | None):
    path = cameras_json or images_dir.parent / "cameras.json"
    if not pathlib.Path(path).is_file():
        return None
    data = read_json(path)
    if "images" not in data or "K" not in data:
        raise InputDataError(f"{path}: expected keys 'K' and 'images'")
    return data


def _control_points(images_dir: pathlib.Path, gcp_file, cfg: SfmConfig):
    """(path, control points, their CRS) of the GCP file in use, or Nones."""
    path = images_dir.parent / GCP_FILE
    if gcp_file is not None:
        path = pathlib.Path(gcp_file)
        if not path.is_file():
            raise InputDataError(f"{gcp_file}: control-point file not found")
    elif not (cfg.gcps and cfg.georeference and path.is_file()):
        return None, None, None
    header, points = read_gcp_list(path)
    return path, points, gcp_crs(header, str(path))


def _known_centres(known: dict | None, photos: list[Photo], cfg: SfmConfig, gcp_frame
                   ) -> tuple[dict, object, str | None]:
    """Camera centres to georeference by, their CRS and where they come from: ``cameras.json`` when it is
    there, else the photos' GPS (in ``cfg.crs``, the control points' projected CRS, or the site's UTM zone)."""
    if known is not None:
        centres = {im["name"]: im.get("gps", im.get("center")) for im in known.get("images", [])}
        return {k: v for k, v in centres.items() if v is not None}, parse_crs(known.get("crs"), "cameras.json"), \
            "cameras.json"
    if not cfg.gps:
        return {}, None, None
    target = cfg.crs or (gcp_frame if gcp_frame is not None and gcp_frame.is_projected else None)
    centres, crs = gps_centres(photos, target)
    missing = len(photos) - len(centres)
    if centres and missing:
        log.warning("%d of %d photos have no GPS position; georeferencing uses the other %d", missing,
                    len(photos), len(centres))
    return centres, crs, ("exif_gps" if centres else None)


def _focal_prior(photos: list[Photo], cfg: SfmConfig) -> tuple[float | None, bool, str | None]:
    """The focal length (pixels) the photos' EXIF gives, whether bundle adjustment keeps it fixed, and why.

    Over a near-planar site seen straight down, focal length and flying height trade against each other:
    bundle adjustment fits both equally well with the focal length tens of percent off, and the model
    comes out stretched in height (the GPS similarity fixes the horizontal scale, not that ratio). So in
    ``auto`` the EXIF focal length stays fixed when every photo's gimbal pitch says nadir, and is refined
    otherwise (oblique views determine it)."""
    f = photos[0].focal_px()
    if f is None:
        return None, False, None
    if cfg.refine_focal != "auto":
        return f, cfg.refine_focal == "no", f"refine_focal: {cfg.refine_focal}"
    pitches = [ph.gimbal_pitch_deg for ph in photos]
    if any(p is None for p in pitches):
        return f, False, "no gimbal pitch in the photos: refined"
    tilt = max(abs(p + 90.0) for p in pitches)
    if tilt <= cfg.nadir_max_tilt_deg:
        return f, True, f"nadir block (gimbal within {tilt:.1f} deg of straight down): kept fixed"
    return f, False, f"oblique photos (up to {tilt:.1f} deg from nadir): refined"


def run_sfm(images_dir, out, cfg: SfmConfig = SfmConfig(), *, cameras_json=None, gcp_file=None) -> SfmResult:
    """SfM of the images in ``images_dir`` into ``out``; ``gcp_file``: an OpenDroneMap ``gcp_list.txt``
    (default: ``images_dir/../gcp_list.txt`` when present and ``cfg.gcps``)."""
    import pycolmap

    images_dir = pathlib.Path(images_dir)
    out = pathlib.Path(out)
    paths = list_images(images_dir)
    width, height, photos, skipped = check_images(paths, images_dir)
    paths = [p for p in paths if p.name not in skipped]
    known = _known_cameras(images_dir, cameras_json)
    gcp_path, gcps, gcp_frame = _control_points(images_dir, gcp_file, cfg)
    centres, centres_crs, centres_from = _known_centres(known, photos, cfg, gcp_frame)
    if cfg.known_poses and known is None:
        raise InputDataError(f"--known-poses needs {images_dir.parent / 'cameras.json'} with poses")
    focal_prior, focal_fixed, focal_why = _focal_prior(photos, cfg) if known is None else (None, False, None)
    model = camera_model(cfg, known)
    timings = {}
    out.parent.mkdir(parents=True, exist_ok=True)
    work = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        db = work / "database.db"
        t = time.perf_counter()
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = model
        if known is not None and cfg.use_known_intrinsics and model == "PINHOLE":
            K = np.asarray(known["K"])
            reader.camera_params = ",".join(str(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        elif focal_prior is not None:
            reader.camera_params = ",".join(str(v) for v in camera_params(model, focal_prior, width, height))
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = num_threads()
        extraction.max_image_size = cfg.max_image_size_px
        extraction.sift.max_num_features = cfg.max_features
        pycolmap.extract_features(db, images_dir, image_names=[p.name for p in paths],
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction)
        timings["features"] = round(time.perf_counter() - t, 2)
        t = time.perf_counter()
        exhaustive = cfg.matcher == "exhaustive" or (cfg.matcher == "auto" and len(paths) <= cfg.exhaustive_max_images)
        verification = pycolmap.TwoViewGeometryOptions()
        verification.ransac.max_num_trials = cfg.verify_max_trials
        if exhaustive:
            pycolmap.match_exhaustive(db, verification_options=verification)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = cfg.sequential_overlap
            pycolmap.match_sequential(db, pairing_options=pairing, verification_options=verification)
        timings["matching"] = round(time.perf_counter() - t, 2)
        t = time.perf_counter()
        if cfg.known_poses:
            rec = _triangulate_known(db, images_dir, work, known)
            others = []
        else:
            opts = pycolmap.IncrementalPipelineOptions()
            opts.num_threads = num_threads()
            opts.random_seed = cfg.seed
            if known is not None and cfg.use_known_intrinsics and model == "PINHOLE":
                opts.ba_refine_focal_length = False
                opts.ba_refine_principal_point = False
            elif focal_fixed:
                opts.ba_refine_focal_length = False
            recs = pycolmap.incremental_mapping(db, images_dir, work / "models", options=opts)
            if not recs:
                raise SfmError(f"{images_dir}: no model could be built (too few matches between the images)")
            order = sorted(recs, key=lambda k: -recs[k].num_reg_images())
            rec = recs[order[0]]
            others = [recs[k].num_reg_images() for k in order[1:]]
            if others:
                log.warning("SfM built %d models; keeping the largest (%d images), others: %s", len(recs),
                            rec.num_reg_images(), others)
        timings["mapping"] = round(time.perf_counter() - t, 2)
        n_reg = rec.num_reg_images()
        if n_reg < cfg.min_registered_ratio * len(paths):
            raise SfmError(f"only {n_reg} of {len(paths)} images registered (minimum "
                           f"{cfg.min_registered_ratio:.0%}); more overlap or texture is needed")
        intrinsics = _intrinsics_report(rec, focal_prior, focal_fixed, focal_why)
        georef = {"method": "known_poses"} if cfg.known_poses else {"method": None}
        if cfg.georeference and not cfg.known_poses and (centres or gcps):
            georef = _georeference(rec, centres, gcps, cfg)
            if gcp_path is not None:
                georef["gcp_file"] = str(gcp_path)
        georeferenced = georef["method"] is not None
        georef_rmse = georef.get("rmse_m")
        crs = {"gcp": gcp_frame, "camera_centres": centres_crs, "known_poses": centres_crs}.get(georef["method"])
        if georef["method"] == "camera_centres":
            georef["centres_from"] = centres_from
        if not georeferenced:
            crs = SFM_ARBITRARY
            log.warning("THE MODEL IS NOT GEOREFERENCED: no control points and no camera positions (GPS) were "
                        "usable, so its scale is arbitrary; metric stages (ground, buildings, evaluation in "
                        "metres) will refuse it")
        elif crs is None:
            log.warning("the model is placed in the control points' or cameras' frame, but that frame names no "
                        "CRS: outputs will carry none")
        georef["crs"] = crs_label(crs)
        images_used = images_dir.resolve()
        if rec.cameras[next(iter(rec.cameras))].model.name not in PINHOLE_MODELS:
            t = time.perf_counter()
            rec = undistort(rec, images_dir, work)
            timings["undistortion"] = round(time.perf_counter() - t, 2)
            images_used = out.resolve() / "images"
            cam = next(iter(rec.cameras.values()))
            intrinsics["undistorted"] = {"model": cam.model.name, "params": [round(float(v), 6) for v in cam.params],
                                         "size": [cam.width, cam.height], "images_from": str(images_dir.resolve())}
            log.info("undistorted the %d registered images to a %dx%d pinhole camera (%s)", n_reg, cam.width,
                     cam.height, images_used)
        (work / "sparse").mkdir()
        rec.write(str(work / "sparse"))
        write_ply(work / "points.ply", dataclasses.replace(sparse_cloud(rec), crs=crs))
        info = {"images_dir": str(images_used), "n_images": len(paths), "n_registered": n_reg, "n_points": rec.num_points3D(),
                "image_size": [width, height], "georeferenced": georeferenced, "georef_rmse_m": georef_rmse,
                "crs": crs_text(crs), "georeferencing": georef, "skipped_images": skipped,
                "photos": {"with_gps": sum(ph.has_gps for ph in photos), "camera": photos[0].model,
                           "focal_35mm": photos[0].focal_35mm},
                "intrinsics": intrinsics, "other_models_registered": others, "matcher": "exhaustive" if exhaustive else "sequential",
                "unregistered": sorted(set(p.name for p in paths) - {im.name for im in rec.images.values()
                                                                      if im.has_pose}),
                "timings_s": timings, "config": dataclasses.asdict(cfg)}
        write_json(work / "sfm.json", info)
        (work / "database.db").unlink()
        shutil.rmtree(work / "models", ignore_errors=True)
        if out.exists():
            shutil.rmtree(out)
        work.rename(out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return SfmResult(out, len(paths), n_reg, info["n_points"], georeferenced, georef_rmse, others, timings,
                     georef["method"], georef.get("gcp_check_rmse_m"), crs_text(crs), georef.get("centres_from"),
                     skipped)


def _intrinsics_report(rec, prior: float | None, fixed: bool, why: str | None) -> dict:
    """The camera the model ended with, against the EXIF prior; a refined focal length far from the prior
    is warned about (in a nadir block it means a model stretched or squashed in height)."""
    cam = next(iter(rec.cameras.values()))
    out = {"model": cam.model.name, "params": [round(float(v), 6) for v in cam.params],
           "focal_px": round(float(cam.focal_length_x), 3)}
    if prior is not None:
        change = float(cam.focal_length_x) / prior - 1.0
        out.update(focal_prior_px=round(prior, 3), focal_fixed=fixed, focal_rule=why,
                   focal_change=round(change, 4))
        if not fixed and abs(change) > 0.10:
            log.warning("bundle adjustment moved the focal length %+.0f%% from the EXIF prior (%.0f -> %.0f px): "
                        "if the photos look straight down at a flat site, the model's heights are off by about "
                        "as much; refine_focal: no keeps the prior", 100 * change, prior, cam.focal_length_x)
    return out


def _georeference(rec, centres: dict, gcps: dict | None, cfg: SfmConfig) -> dict:
    """Move ``rec`` into the surveyed frame: by the control points when at least three are placed (they
    are what a survey measures to centimetres), else by the known camera centres (GPS: decimetres to
    metres). Returns what was used and how well it fits (``sfm.json``'s ``georeferencing``)."""
    import pycolmap

    out: dict = {"method": None}
    fit = None
    if gcps:
        placed, skipped = triangulate_gcps(rec, gcps, max_error_px=cfg.gcp_max_error_px)
        out.update(gcps_in_file=len(gcps), gcps_used=[p.name for p in placed], gcps_skipped=skipped)
        for name, why in skipped.items():
            log.warning("control point %s not used: %s", name, why)
        if len(placed) >= 3:
            try:
                g = gcp_similarity(placed)
            except InputDataError as e:           # collinear targets: the rotation about their line is free
                log.warning("control points not used: %s", e)
                out["gcp_problem"] = str(e)
            else:
                fit = g.fit
                out.update(method="gcp", rmse_m=float(fit.rmse), gcp_residuals_m=g.residuals_m,
                           gcp_check_m=g.check_m, gcp_check_rmse_m=g.check_rmse_m,
                           gcp_reprojection_px={p.name: p.rms_px for p in placed})
        else:
            log.warning("only %d control point(s) placed, 3 needed: georeferencing by camera centres", len(placed))
    gps = centres
    names, est, ref = [], [], []
    for im in rec.images.values():
        if im.has_pose and gps.get(im.name) is not None:
            names.append(im.name)
            est.append(im.projection_center())
            ref.append(gps[im.name])
    if fit is None:
        if not gps:
            return out
        if len(names) < 3:
            raise SfmError(f"georeferencing needs >= 3 registered images with known centres, got {len(names)}")
        fit = solve_similarity(np.asarray(est), np.asarray(ref), names=names)
        d = fit.transform.apply(np.asarray(est)) - np.asarray(ref)
        out.update(method="camera_centres", rmse_m=float(fit.rmse), cameras_used=len(names),
                   camera_residual_median_m=float(np.median(np.linalg.norm(d, axis=1))),
                   camera_residuals_m={n: [round(float(v), 3) for v in r] for n, r in zip(names, d)})
    elif names:     # how far the known centres lie from where the control points put the cameras
        d = fit.transform.apply(np.asarray(est)) - np.asarray(ref)
        out["camera_centre_rmse_m"] = float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))
    T = fit.transform
    rec.transform(pycolmap.Sim3d(T.scale, pycolmap.Rotation3d(T.R), T.t))
    log.info("georeferenced by %s: scale %.4f, residual RMSE %.3f m", out["method"], T.scale, fit.rmse)
    out["transform"] = T.to_json()
    return out


def _triangulate_known(db: pathlib.Path, images_dir: pathlib.Path, work: pathlib.Path, known: dict):
    """A reconstruction with the given intrinsics and poses; points triangulated from the matches."""
    import pycolmap

    database = pycolmap.Database.open(str(db))
    db_images = {im.name: im for im in database.read_all_images()}
    cameras = database.read_all_cameras()
    database.close()
    poses = {im["name"]: np.asarray(im["viewmat"], dtype=np.float64) for im in known["images"]}
    K = np.asarray(known["K"], dtype=np.float64)
    rec = pycolmap.Reconstruction()
    for cam in cameras:
        cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]] if cam.model.name == "PINHOLE" else cam.params
        rec.add_camera_with_trivial_rig(cam)
    missing = [n for n in db_images if n not in poses]
    if missing:
        raise InputDataError(f"--known-poses: no pose for {missing[0]} in cameras.json")
    for name, im in db_images.items():
        V = poses[name]
        image = pycolmap.Image(name=name, camera_id=im.camera_id, image_id=im.image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(V[:3, :4]))
    (work / "models").mkdir(exist_ok=True)
    return pycolmap.triangulate_points(rec, str(db), str(images_dir), str(work / "models"))


def sparse_cloud(rec) -> PointCloud:
    ids = list(rec.points3D.keys())
    pts = [rec.points3D[i] for i in ids]
    xyz = np.array([p.xyz for p in pts]).reshape(-1, 3)
    return PointCloud(xyz, {"rgb": np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3),
                            "error_px": np.array([p.error for p in pts], dtype=np.float32),
                            "track_length": np.array([p.track.length() for p in pts], dtype=np.uint16),
                            "point_id": np.array(ids, dtype=np.int64)})


def load_model(sfm_dir):
    """The sparse model written by :func:`run_sfm`."""
    import pycolmap

    sfm_dir = pathlib.Path(sfm_dir)
    if not (sfm_dir / "sparse").is_dir():
        raise InputDataError(f"{sfm_dir}: no sparse/ model (run gsrecon sfm first)")
    return pycolmap.Reconstruction(str(sfm_dir / "sparse")), json.loads((sfm_dir / "sfm.json").read_text())
