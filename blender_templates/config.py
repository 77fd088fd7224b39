"""Rendering configuration: a commented default dict, merged with user overrides.

Every key is listed here with its unit; :func:`make_config` refuses unknown keys (with the
closest known names) and values of the wrong type (``posekit.config_merge``, the merger
of matcher.train as well), so a typo never silently falls back to a default. The merged config
is stored in the bank (``/meta/config``) and compared on ``--resume``.
Units: lengths in mm, angles in degrees, light energy in W (Blender point-light Watts, for the
metre-scale scene this package builds), colours linear RGB in [0, 1].
"""

from __future__ import annotations

from posekit.config_merge import merge_config

# LINEMOD camera (BOP lm), used by full-frame renders unless K is given.
LINEMOD_K = [[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]]

DEFAULT_CONFIG: dict = {
    # ---- what is rendered
    "size_px": 224,  # side of the square template crop (px); 64 for the Base network
    "box_side_mm": 200.0,  # virtual square around the object that spans the crop (0.2 m)
    "full_frame": False,  # True: render the whole camera image (full_frame_K) instead of crops
    "full_frame_K": LINEMOD_K,  # 3x3 intrinsics (px) of full-frame renders
    "full_frame_size": [640, 480],  # (width, height) px of full-frame renders
    "inplane": "rotate",  # "rotate": in-plane variants from one render (exact); "render": each
    # ---- engine
    "engine": "cycles",  # "cycles" (path tracing, default) or "workbench" (fast OpenGL preview)
    # Sampling, tuned with benchmarks/render.py (PSNR inside the mask >= 35 dB against 1024
    # samples): 0 = automatic, i.e. 8 samples + OpenImageDenoise for images >= 128 px when the
    # build has OIDN, else 28 samples (< 128 px) or 24 samples (>= 128 px) without denoiser
    # (44 / 28 on Blender < 3.5, which has no light tree).
    "samples": 0,  # Cycles samples per pixel; 0 = automatic (above). Reference: 1024
    "adaptive_threshold": 0.02,  # Cycles adaptive-sampling noise threshold; 0 = no adaptive
    # sampling (the reference used 0.01 with 1024 samples)
    "adaptive_min_samples": 0,  # 0 = Cycles' automatic minimum
    "denoise": "auto",  # "auto": OIDN where it helps (>= 128 px) and exists; "on"; "off"
    "denoise_quality": "FAST",  # OIDN quality (Blender >= 4.1): "HIGH", "BALANCED", "FAST"
    "render_region": True,  # render only the object's projected bounding box (+3 px); exact
    "max_bounces": 3,  # total light-path bounces (BlenderProc default)
    "diffuse_bounces": 3,
    "glossy_bounces": 0,  # the reference's: no glossy bounces
    "transmission_bounces": 3,
    "transparent_bounces": 3,
    "pixel_filter_px": 1.5,  # Blackman-Harris filter width (Cycles default)
    "threads": 0,  # CPU threads for Cycles; 0 = all cores
    "seed": 0,  # Cycles sampling seed (renders are deterministic for a given seed)
    "workbench_aa": "8",  # Workbench anti-aliasing: "OFF", "FXAA", "5", "8", "11", "16", "32"
    # ---- look (BlenderProc-style scene of the reference)
    "world_grey": 0.05,  # world background colour (linear grey), lights the object only
    # Three point lights fixed in the camera frame (OpenCV axes: x right, y down, z forward; mm)
    # of each view's in-plane-0 camera, so shading is camera-relative and in-plane variants are
    # exact rotations of one image (see inplane.py). ~2-3 m from the object: 200 W gives a
    # diffuse surface about its own albedo in brightness.
    "lights": [
        {"position_mm": [-1500.0, -2000.0, -800.0], "energy_w": 200.0},  # key, upper left
        {"position_mm": [2200.0, -700.0, -800.0], "energy_w": 200.0},  # fill, right
        {"position_mm": [0.0, 2000.0, -300.0], "energy_w": 20.0},  # weak light from below
    ],
    "light_radius_mm": 50.0,  # radius of the point lights (soft shadows); 0 = hard
    "grey": 0.4,  # base colour of meshes without vertex colours or texture (T-LESS)
    "roughness": 0.5,  # principled BSDF roughness of every material
    # ---- outputs
    "mask_alpha": 0.5,  # a pixel is in the mask when its coverage (alpha) >= this
    # ---- geometry checks and batching
    # An object larger than the virtual box (LM iron 278 mm, lamp 283 mm at 200 mm) is rendered
    # clipped at the crop border, as its query crops are (templates/fit.py; recorded in config
    # "clipped").
    # Refused as mistakes: a diameter (mm) below / above these multiples of box_side_mm (of a
    # full frame: the side of the square its image shows at the camera distance), i.e. wrong
    # units (10 mm .. 1000 mm at the 200 mm box) ...
    "min_diameter_boxes": 0.05,
    "max_diameter_boxes": 5.0,
    # ... and nearly all of the object outside the image: more than this fraction of its
    # vertices outside in every view, even the best one (a 280 mm ball at the 200 mm box: 59 %)
    "max_outside_fraction": 0.9,
    "batch_rows": 16,  # rows per BankWriter.append
}

CHOICES = {
    "engine": ("cycles", "workbench"),
    "inplane": ("rotate", "render"),
    "denoise": ("auto", "on", "off"),
    "denoise_quality": ("HIGH", "BALANCED", "FAST"),
    "workbench_aa": ("OFF", "FXAA", "5", "8", "11", "16", "32"),
}


def make_config(overrides: dict | None = None) -> dict:
    """The default config updated with ``overrides`` (a deep copy; unknown keys are refused)."""
    config = merge_config(DEFAULT_CONFIG, overrides)
    for key, allowed in CHOICES.items():
        if config[key] not in allowed:
            raise ValueError(f"config {key!r}: {config[key]!r} is not one of {allowed}")
    if int(config["size_px"]) < 8:
        raise ValueError(f"config 'size_px': must be >= 8, got {config['size_px']}")
    if config["samples"] < 0:
        raise ValueError(f"config 'samples': must be >= 1, or 0 for automatic, got "
                         f"{config['samples']}")
    for light in config["lights"]:
        if set(light) != {"position_mm", "energy_w"} or len(light["position_mm"]) != 3:
            raise ValueError(f"config 'lights': each light is {{'position_mm': [x, y, z], "
                             f"'energy_w': W}}, got {light!r}")
    return config


AUTO_DENOISE_MIN_PX = 128  # OIDN blurs vertex-colour detail of smaller images more than it helps


def sampling_plan(config: dict, width: int, height: int, oidn_available: bool,
                  light_tree: bool = True) -> tuple[int, bool]:
    """(samples, use_denoiser) for an image size, resolving ``samples=0`` and ``denoise="auto"``.

    Automatic samples (PSNR >= 35 dB inside the mask against 1024 samples on the LM cat,
    ``benchmarks/render.py``): 8 + OIDN for >= 128 px; else 28 (< 128 px) or 24 (>= 128 px).
    Without the light tree (Blender < 3.5) light selection is noisier: 44 and 28 instead.
    Raises ValueError for ``denoise="on"`` without OIDN.
    """
    large = min(width, height) >= AUTO_DENOISE_MIN_PX
    if config["denoise"] == "on":
        if not oidn_available:
            raise ValueError("denoise='on' but this Blender was built without OpenImageDenoise "
                             "(Debian's blender is); use denoise='auto' or 'off', or bpy from PyPI")
        denoise = True
    else:
        denoise = config["denoise"] == "auto" and oidn_available and large
    if config["samples"]:
        return int(config["samples"]), denoise
    if denoise:
        return 8, True
    if light_tree:
        return (24 if large else 28), False
    return (28 if large else 44), False
