"""The physics of a CFD case: its fields and boundary conditions, schemes, solver settings, sampling, and
the tree canopies.

Inlet: the log-law ABL of friction velocity u* = κ U_ref / ln((z_ref + z0) / z0)
(``atmBoundaryLayerInletVelocity``, ``…InletK``; k-ω SST's ω = u* / (κ √Cμ (z + z0)) by ``exprFixedValue``,
as v1912 has no ω inlet condition; k-ε's ε by ``atmBoundaryLayerInletEpsilon``). Outlet: fixed pressure.
Sides and top: slip. Ground: rough wall functions (``nutkAtmRoughWallFunction``, z0); buildings: smooth
wall functions. Second-order (linear-upwind) convection, SIMPLE with residual control at ``tolerance``.

Sampling: ``probes`` at the monitoring points every iteration, and at every written time the ``pedestrian``
surface: for each ground face, the velocity of the cell ``probe_height_m`` above its centre (sampled
patchInternalField with a vertical offset, cell values): the terrain-following pedestrian-level sample of
the cell-centre speeds the wind rasters are kriged from.

Canopies (the paper's eqs. 14-16). ``drag`` (with k-ω SST): each crown a vertical cylinder of cells
(topoSet into the zone ``trees``) with S_u = −C_d a |U| U (explicitPorositySource, Darcy-Forchheimer with
d = 0 and f = 2 C_d a). ``lopes-da-costa`` (with k-ε, v1912's ``kEpsilonLopesdaCosta``): each crown the
cells under its top disc (``powerLawLopesdaCosta``, C1 = 2: the same S_u) whose leaf area density is a
from the crown's base up and 0 below it, and the turbulence sources S_k = C_d a (β_p |U|³ − β_d |U| k) and
S_ε = C_d a (C_ε β_p ε/k |U|³ − C_ε β_d |U| ε).
"""

from __future__ import annotations

import math
import pathlib

import numpy as np
import trimesh

from gsrecon.cfd.config import CMU, KAPPA, NU_AIR, CfdConfig, friction_velocity
from gsrecon.cfd.foam import Raw, write_dict

WALLS = ("ground", "buildings")
PEDESTRIAN = "pedestrian"          # the function object of the pedestrian-level sample
NO_ROTATION = {"origin": (0, 0, 0), "rotation": {"type": "none"}}     # porosity models' frame: the case's


def write_physics(case: pathlib.Path, cfg: CfdConfig, probes: np.ndarray) -> None:
    """Fields, boundary conditions, the turbulence model, schemes, solution controls and sampling."""
    us = friction_velocity(cfg)
    k_in = us ** 2 / math.sqrt(CMU)
    z0 = cfg.z0_m
    abl = {"flowDir": (1, 0, 0), "zDir": (0, 0, 1), "Uref": cfg.u_ref_ms, "Zref": cfg.z_ref_m,
           "z0": Raw(f"uniform {z0:g}"), "zGround": Raw("uniform 0")}
    slip = {"type": "slip"}

    def field(name, cls, dims, internal, inlet, outlet, wall):
        bf = {"inlet": inlet, "outlet": outlet, "sides": slip, "top": slip}
        bf.update({w: wall(w) for w in WALLS})
        write_dict(case / "0" / name, {"dimensions": Raw(dims), "internalField": Raw(internal), "boundaryField": bf},
                   cls=cls, location="0")

    def outflow(value: str) -> dict:
        return {"type": "inletOutlet", "inletValue": Raw(value), "value": Raw(value)}

    u_init = f"uniform ({cfg.u_ref_ms:g} 0 0)"
    field("U", "volVectorField", "[0 1 -1 0 0 0 0]", u_init,
          {"type": "atmBoundaryLayerInletVelocity", **abl, "value": Raw(u_init)},
          {"type": "inletOutlet", "inletValue": Raw("uniform (0 0 0)"), "value": Raw(u_init)},
          lambda w: {"type": "noSlip"})
    field("p", "volScalarField", "[0 2 -2 0 0 0 0]", "uniform 0", {"type": "zeroGradient"},
          {"type": "fixedValue", "value": Raw("uniform 0")}, lambda w: {"type": "zeroGradient"})
    k0 = f"uniform {k_in:.6g}"
    field("k", "volScalarField", "[0 2 -2 0 0 0 0]", k0, {"type": "atmBoundaryLayerInletK", **abl, "value": Raw(k0)},
          outflow(k0), lambda w: {"type": "kqRWallFunction", "value": Raw(k0)})
    if cfg.turbulence_model == "kOmegaSST":
        dissipation = "omega"
        om = us / (KAPPA * math.sqrt(CMU))
        w0 = f"uniform {om / (cfg.z_ref_m + z0):.6g}"
        field("omega", "volScalarField", "[0 0 -1 0 0 0 0]", w0,
              {"type": "exprFixedValue", "value": Raw(w0), "valueExpr": Raw(f'"{om:.8g} / (pos().z() + {z0:g})"')},
              outflow(w0), lambda w: {"type": "omegaWallFunction", "value": Raw(w0)})
    else:
        dissipation = "epsilon"
        e0 = f"uniform {us ** 3 / (KAPPA * (cfg.z_ref_m + z0)):.6g}"
        field("epsilon", "volScalarField", "[0 2 -3 0 0 0 0]", e0,
              {"type": "atmBoundaryLayerInletEpsilon", **abl, "value": Raw(e0)},
              outflow(e0), lambda w: {"type": "epsilonWallFunction", "value": Raw(e0)})
    field("nut", "volScalarField", "[0 2 -1 0 0 0 0]", "uniform 0", {"type": "calculated", "value": Raw("uniform 0")},
          {"type": "calculated", "value": Raw("uniform 0")},
          lambda w: ({"type": "nutkAtmRoughWallFunction", "z0": Raw(f"uniform {z0:g}"), "value": Raw("uniform 0")}
                     if w == "ground" else {"type": "nutkWallFunction", "value": Raw("uniform 0")}))
    write_dict(case / "constant/transportProperties", {"transportModel": "Newtonian", "nu": NU_AIR})
    write_dict(case / "constant/turbulenceProperties", {
        "simulationType": "RAS", "RAS": {"RASModel": cfg.turbulence_model, "turbulence": "on", "printCoeffs": "off"}})
    _write_control(case, cfg, probes)
    fields = ("U", "k", dissipation)
    grads = {"default": Raw("Gauss linear")}
    grads.update({f"grad({f})": Raw("cellLimited Gauss linear 1") for f in fields})
    divs = {"default": "none"}
    divs.update({f"div(phi,{f})": Raw(f"bounded Gauss linearUpwind grad({f})") for f in fields})
    divs["div((nuEff*dev2(T(grad(U)))))"] = Raw("Gauss linear")
    write_dict(case / "system/fvSchemes", {
        "ddtSchemes": {"default": "steadyState"}, "gradSchemes": grads, "divSchemes": divs,
        "laplacianSchemes": {"default": Raw("Gauss linear limited corrected 0.33")},
        "interpolationSchemes": {"default": "linear"}, "snGradSchemes": {"default": Raw("limited corrected 0.33")},
        "wallDist": {"method": "meshWave"}})
    smooth = {"solver": "smoothSolver", "smoother": "GaussSeidel", "tolerance": 1e-8, "relTol": 0.1, "nSweeps": 1}
    tol = cfg.tolerance
    write_dict(case / "system/fvSolution", {
        "solvers": {"p": {"solver": "GAMG", "smoother": "GaussSeidel", "tolerance": 1e-7, "relTol": 0.1},
                    f'"(U|k|{dissipation})"': smooth},
        "SIMPLE": {"nNonOrthogonalCorrectors": 0, "consistent": "yes",
                   "residualControl": {"p": tol, "U": tol, f'"(k|{dissipation})"': tol}},
        "relaxationFactors": {"fields": {"p": 1.0}, "equations": {"U": 0.9, f'"(k|{dissipation})"': 0.7}},
    })
    write_dict(case / "system/decomposeParDict", {"numberOfSubdomains": cfg.processes, "method": "hierarchical",
                                                  "coeffs": {"n": (cfg.processes, 1, 1), "order": "xyz"}})


def _write_control(case: pathlib.Path, cfg: CfdConfig, probes: np.ndarray) -> None:
    probe_list = Raw("(\n" + "\n".join(f"        ({x:.4f} {y:.4f} {z:.4f})" for x, y, z in probes) + "\n    )")
    sample = (f"(\n        ped {{ type patchInternalField; patches (ground); offsetMode uniform; "
              f"offset (0 0 {cfg.probe_height_m:g}); interpolate false; }}\n    )")
    write_dict(case / "system/controlDict", {
        "application": "simpleFoam", "libs": Raw('("libatmosphericModels.so")'),
        "startFrom": "latestTime", "startTime": 0, "stopAt": "endTime", "endTime": cfg.iterations, "deltaT": 1,
        "writeControl": "timeStep", "writeInterval": min(cfg.write_every, cfg.iterations), "purgeWrite": 2,
        "writeFormat": "ascii", "writePrecision": 8, "writeCompression": "off", "timeFormat": "general",
        "timePrecision": 6, "runTimeModifiable": "false",
        "functions": {
            "probes": {"type": "probes", "libs": Raw('("libsampling.so")'), "writeControl": "timeStep",
                       "writeInterval": 1, "fields": Raw("(U k)"), "interpolationScheme": "cellPoint",
                       "probeLocations": probe_list},
            PEDESTRIAN: {"type": "surfaces", "libs": Raw('("libsampling.so")'), "writeControl": "writeTime",
                         "surfaceFormat": "raw", "fields": Raw("(U)"), "interpolationScheme": "cell",
                         "surfaces": Raw(sample)}},
    })


def write_canopies(case: pathlib.Path, crowns: np.ndarray, cfg: CfdConfig, ground) -> int:
    """The tree crowns [T, 5] (case frame: x, y, radius, bottom z, top z) as canopies of ``cfg.canopy``;
    ``ground(x, y)``: the terrain's height in the case. Returns the number of crowns."""
    if not cfg.trees or len(crowns) == 0:
        return 0
    if cfg.canopy == "drag":
        _drag_zone(case, crowns, cfg)
    else:
        _lopes_da_costa(case, crowns, cfg, ground)
    return len(crowns)


def _drag_zone(case: pathlib.Path, crowns: np.ndarray, cfg: CfdConfig) -> None:
    actions = []
    for i, (cx, cy, r, z0, z1) in enumerate(crowns):
        actions.append(f"    {{ name treeCells; type cellSet; action {'new' if i == 0 else 'add'}; source cylinderToCell; "
                       f"p1 ({cx:.3f} {cy:.3f} {z0:.3f}); p2 ({cx:.3f} {cy:.3f} {z1:.3f}); radius {r:.3f}; }}")
    actions.append("    { name trees; type cellZoneSet; action new; source setToCellZone; set treeCells; }")
    write_dict(case / "system/topoSetDict", {"actions": Raw("(\n" + "\n".join(actions) + "\n)")})
    f = 2 * cfg.tree_drag_cd * cfg.leaf_area_density
    write_dict(case / "constant/fvOptions", {"canopy": {
        "type": "explicitPorositySource",
        "explicitPorositySourceCoeffs": {
            "selectionMode": "cellZone", "cellZone": "trees", "type": "DarcyForchheimer",
            "d": (0, 0, 0), "f": (f, f, f),
            "coordinateSystem": NO_ROTATION}}})


def crown_disc(x: float, y: float, r: float, z: float, sides: int = 24) -> trimesh.Trimesh:
    """A crown's top: a flat disc (a polygon of ``sides``) at height ``z``."""
    t = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    v = np.column_stack([np.r_[x, x + r * np.cos(t)], np.r_[y, y + r * np.sin(t)], np.full(sides + 1, z)])
    faces = np.column_stack([np.zeros(sides, int), 1 + np.arange(sides), 1 + (np.arange(sides) + 1) % sides])
    return trimesh.Trimesh(v, faces, process=False)


def _lopes_da_costa(case: pathlib.Path, crowns: np.ndarray, cfg: CfdConfig, ground) -> None:
    tri = case / "constant" / "triSurface"
    tri.mkdir(parents=True, exist_ok=True)
    a = cfg.leaf_area_density
    options = {}
    for i, (cx, cy, r, z0, z1) in enumerate(crowns):
        name = f"crown{i + 1:04d}"
        crown_disc(cx, cy, r, z1).export(str(tri / f"{name}.stl"), file_type="stl_ascii")
        g = float(ground(np.array([cx]), np.array([cy]))[0])
        base = float(np.clip((z0 - g) / max(z1 - g, 1e-6), 0.0, 0.999))      # the crown's base, share of height
        table = Raw(f"table ((0 0) ({max(base - 1e-3, 0):.4f} 0) ({base:.4f} {a:g}) (1 {a:g}))")
        options[name] = {"type": "explicitPorositySource", "explicitPorositySourceCoeffs": {
            "selectionMode": "all", "type": "powerLawLopesdaCosta",
            "Cd": cfg.tree_drag_cd, "C1": 2.0, "Sigma": table,
            "zDir": (0, 0, 1), "searchSpan": round(float(z1 - g) + 2.0, 3),
            "topSurface": f"{name}.stl", "groundPatches": Raw("(ground)"),
            "betap": cfg.canopy_beta_p, "betad": cfg.canopy_beta_d,
            "C4": cfg.canopy_c_eps, "C5": cfg.canopy_c_eps, "coordinateSystem": NO_ROTATION}}
    write_dict(case / "constant/fvOptions", options)
