"""Every subcommand of ``gsrecon``: the module of :mod:`gsrecon.cli` that defines it and its one-line help.

``gsrecon`` imports only the module of the subcommand it is given (pip's way with its commands), so that
``gsrecon --version``, ``gsrecon --help`` and ``gsrecon ground`` do not load torch, Lightning or
matplotlib; the others are listed by their help line."""

from __future__ import annotations

COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("town", "write a synthetic UAV town and its ground truth"),
    "validate": ("town", "validate a CityJSON file (schema, references, watertight solids)"),
    "sfm": ("images", "images -> georeferenced sparse model (pycolmap)"),
    "partition": ("images", "split the sparse model into blocks and assign images"),
    "fit": ("images", "per-block Gaussian-splatting training (Lightning, checkpoints, TensorBoard)"),
    "export": ("images", "dense cloud, true orthophoto and DSM from fitted blocks"),
    "segment": ("images", "tree mask of an orthophoto (sliding window, ONNX Runtime or PyTorch)"),
    "canopy": ("images", "tree-canopy labels from classified lidar on an orthophoto's grid"),
    "train-treeseg": ("treeseg", "train the tree U-Net (LightningCLI: fit --config configs/treeseg.yaml)"),
    "export-onnx": ("treeseg", "checkpoint -> ONNX, checked against PyTorch with ONNX Runtime"),
    "ground": ("clouds", "ground / non-ground classification and DTM (CSF + re-test)"),
    "buildings": ("clouds", "building solids from a cloud (LoD2.2 over the roof planes, LoD1.2 boxes where that "
                            "fails)"),
    "register": ("fusion", "register a source cloud onto a target (similarity + ICP)"),
    "fuse": ("fusion", "fuse registered clouds (denser source wins per cell)"),
    "mesh": ("fusion", "mesh a cloud (Poisson or ball pivoting)"),
    "precision": ("fusion", "model vs field distances: delta and sigma (Table 1 layout)"),
    "distances": ("fusion", "cloud-to-cloud or cloud-to-mesh distances"),
    "cfd": ("cfd", "urban wind: OpenFOAM cases per wind direction around the buildings, solved"),
    "cfd-comfort": ("cfd", "pedestrian comfort at the monitoring points from a station's wind records (Weibull "
                           "per direction, eq. 20)"),
    "cfd-grid": ("cfd", "the speed ratio at pedestrian level on a raster (ordinary kriging of the monitoring "
                        "points; variogram by leave-one-out)"),
    "cfd-gci": ("cfd", "grid convergence index over three solved cases (coarse, base, fine)"),
    "evaluate": ("evaluate", "metrics against ground truth"),
    "run": ("run", "run the pipeline stages in one run folder"),
    "stages": ("run", "list the stages: built or not, config section, inputs, outputs"),
    "report": ("show", "HTML report of a run folder (stage table, pictures, building tables)"),
    "viewer": ("show", "offline web viewer (CesiumJS) of a run folder"),
    "serve": ("show", "serve a viewer site on http://127.0.0.1:PORT/"),
}


def help_of(name: str) -> str:
    """The help line of subcommand ``name``."""
    return COMMANDS[name][1]
