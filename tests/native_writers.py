"""Fixture writers: tiny dataset trees in each dataset's native layout, encoding a KNOWN disparity.

Every writer encodes the disparity with the dataset's own rule (depth with its units and camera, RGB packing,
float16 bits, HDF5 at twice the size, gzip JSON annotations...), written here independently of
`stereo.io` (only OpenCV, NumPy, h5py), and returns what the loader must give back: the disparity, the
`valid` and `nocc` masks, and the tolerance the encoding's quantisation allows.
"""
from __future__ import annotations

import gzip
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

H, W = 12, 16
INVALID = (slice(0, 2), slice(0, 3))      # top-left corner: no GT (also catches flipped rows)
OCCLUDED = (slice(5, 7), slice(10, 14))    # GT exists but occluded


@dataclass
class Expected:
    name: str
    disp: np.ndarray
    valid: np.ndarray
    nocc: np.ndarray
    atol: float | np.ndarray


def known_disparity(offset: float = 8.0) -> np.ndarray:
    """Asymmetric in x and y (a transposed or flipped read fails), between `offset` and offset + 28 px."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    return (offset + 0.5 * x + 1.7 * y + ((x * y) % 5) * 0.3).astype(np.float32)


def masks(occlusion: bool) -> tuple[np.ndarray, np.ndarray]:
    valid = np.ones((H, W), bool)
    valid[INVALID] = False
    nocc = valid.copy()
    if occlusion:
        nocc[OCCLUDED] = False
    return valid, nocc


def image(path: Path, seed: int, alpha: bool = False) -> None:
    """A random RGB image (JPEG or PNG by suffix; RGBA PNG with alpha=True, like re-saved SceneFlow files)."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (H, W, 4 if alpha else 3), dtype=np.uint8)
    if alpha:
        img[..., 3] = 255
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def png(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), arr)


def pfm(path: Path, arr: np.ndarray, big_endian: bool = False, trailing_spaces: bool = False) -> None:
    """PFM written by hand: rows bottom-to-top, scale sign gives the byte order."""
    path.parent.mkdir(parents=True, exist_ok=True)
    pad = b"  " if trailing_spaces else b""
    header = b"Pf" + pad + b"\n" + f"{arr.shape[1]} {arr.shape[0]}".encode() + pad + b"\n"
    header += (b"1.0" if big_endian else b"-1.0") + b"\n"
    rows = np.ascontiguousarray(arr[::-1]).astype(">f4" if big_endian else "<f4")
    path.write_bytes(header + rows.tobytes())


def pair(left: Path, right: Path, seed: int = 0, alpha: bool = False) -> None:
    image(left, seed, alpha)
    image(right, seed + 1, alpha)


def scaled_png16(path: Path, disp: np.ndarray, valid: np.ndarray, scale: float) -> float:
    png(path, np.where(valid, np.round(disp * scale), 0).astype(np.uint16))
    return 0.5 / scale + 1e-6


def depth_tolerance(disp: np.ndarray, numerator: float, step: float) -> np.ndarray:
    """|d(D) - d(D ± step/2)| ≈ d² / numerator · step/2: the disparity error of a depth rounded to `step`."""
    return disp.astype(np.float64) ** 2 / numerator * step * 0.5 * 1.05 + 1e-5


# ---------------------------------------------------------------------------------------------- writers


def write_sceneflow(root: Path) -> list[Expected]:
    out = []
    for subset, rel, seed in (("FlyingThings3D", "TRAIN/A/0000", 0), ("Monkaa", "a_rain_of_stones_x2", 10)):
        for pass_ in ("clean", "final"):
            frames = root / subset / f"frames_{pass_}pass" / rel
            pair(frames / "left" / "0006.png", frames / "right" / "0006.png", seed + (pass_ == "final"), alpha=True)
        disp = known_disparity(8.0 + seed)
        valid, nocc = masks(False)
        stored = disp.copy()
        stored[INVALID] = 600.0  # SceneFlow: >= 512 px is not usable GT
        pfm(root / subset / "disparity" / rel / "left" / "0006.pfm", stored, big_endian=subset == "Monkaa",
            trailing_spaces=True)
        out.append(Expected(f"{subset}/{rel}/0006", disp, valid, nocc, 1e-6))
    return out


def _sintel_rgb(disp: np.ndarray) -> np.ndarray:
    r = np.floor(disp / 4.0)
    g = np.floor((disp - 4.0 * r) * 64.0)
    b = np.round((disp - 4.0 * r - g / 64.0) * 16384.0)
    return np.stack([b, g, r], axis=-1).astype(np.uint8)  # OpenCV writes BGR


def write_sintel(root: Path) -> list[Expected]:
    base = root / "training"
    disp = known_disparity()
    valid, nocc = masks(True)
    disp_enc = np.where(valid, disp, 0)
    for pass_, seed in (("clean", 0), ("final", 5)):
        pair(base / f"{pass_}_left" / "alley_1" / "frame_0001.png", base / f"{pass_}_right" / "alley_1" / "frame_0001.png", seed)
    png(base / "disparities" / "alley_1" / "frame_0001.png", _sintel_rgb(disp_enc))
    occ = np.zeros((H, W), np.uint8)
    occ[OCCLUDED] = 255
    png(base / "occlusions" / "alley_1" / "frame_0001.png", occ)
    oof = np.zeros((H, W), np.uint8)
    oof[8, 0:2] = 255  # the match leaves the right image: treated as occluded
    png(base / "outofframe" / "alley_1" / "frame_0001.png", oof)
    nocc = nocc & (oof == 0)
    return [Expected("alley_1/frame_0001", disp, valid, nocc, 2.0 ** -15 + 1e-6)]


FAT_FX = 768.1605834960938


def write_fallingthings(root: Path) -> list[Expected]:
    folder = root / "fat" / "mixed" / "kitchen_0"
    pair(folder / "000000.left.jpg", folder / "000000.right.jpg")
    (folder / "_camera_settings.json").write_text(json.dumps(
        {"camera_settings": [{"name": "left", "intrinsic_settings": {"fx": FAT_FX, "fy": FAT_FX, "cx": 8, "cy": 6}},
                             {"name": "right", "intrinsic_settings": {"fx": FAT_FX}}]}))
    disp = known_disparity()
    valid, nocc = masks(False)
    numerator = FAT_FX * 0.06 * 1e4  # depth unit 0.1 mm, baseline 6 cm
    png(folder / "000000.left.depth.png", np.where(valid, np.round(numerator / disp), 0).astype(np.uint16))
    return [Expected("mixed/kitchen_0/000000", disp, valid, nocc, depth_tolerance(disp, numerator, 1.0))]


def write_vkitti2(root: Path) -> list[Expected]:
    frames = root / "Scene01" / "clone" / "frames"
    pair(frames / "rgb" / "Camera_0" / "rgb_00000.jpg", frames / "rgb" / "Camera_1" / "rgb_00000.jpg")
    disp = known_disparity(2.0)
    valid, nocc = masks(False)
    numerator = 725.0087 * 0.532725 * 100.0  # depth in cm
    png(frames / "depth" / "Camera_0" / "depth_00000.png",
        np.where(valid, np.round(numerator / disp), 65535).astype(np.uint16))
    return [Expected("Scene01/clone/00000", disp, valid, nocc, depth_tolerance(disp, numerator, 1.0))]


def write_tartanair(root: Path) -> list[Expected]:
    traj = root / "abandonedfactory" / "Easy" / "P000"
    pair(traj / "image_left" / "000000_left.png", traj / "image_right" / "000000_right.png")
    disp = known_disparity()
    valid, nocc = masks(False)
    depth = np.where(valid, 80.0 / disp, 0.0).astype(np.float32)  # f 320 px x B 0.25 m, depth in m
    depth[0, 0] = -1.0
    traj.joinpath("depth_left").mkdir(parents=True, exist_ok=True)
    np.save(traj / "depth_left" / "000000_left_depth.npy", depth)
    return [Expected("abandonedfactory/Easy/P000/000000", disp, valid, nocc, 1e-4)]


def write_instereo2k(root: Path) -> list[Expected]:
    folder = root / "train" / "part1" / "000000"
    pair(folder / "left.png", folder / "right.png")
    disp = known_disparity()
    valid, nocc = masks(False)
    atol = scaled_png16(folder / "left_disp.png", disp, valid, 100.0)
    return [Expected("part1/000000", disp, valid, nocc, atol)]


def write_unrealstereo4k(root: Path) -> list[Expected]:
    scene = root / "00003"
    pair(scene / "Image0" / "00007.png", scene / "Image1" / "00007.png")
    disp = known_disparity()
    valid, nocc = masks(False)
    stored = disp.copy()
    stored[0, :3] = 600.0     # >= 512: invalid
    stored[1, :3] = np.nan    # non-finite: invalid
    (scene / "Disp0").mkdir(parents=True, exist_ok=True)
    np.save(scene / "Disp0" / "00007.npy", stored)
    return [Expected("00003/00007", disp, valid, nocc, 1e-6)]


def write_crestereo(root: Path) -> list[Expected]:
    folder = root / "tree"
    pair(folder / "0a1b2c_left.jpg", folder / "0a1b2c_right.jpg")
    disp = known_disparity()
    valid, nocc = masks(False)
    atol = scaled_png16(folder / "0a1b2c_left.disp.png", disp, valid, 32.0)
    return [Expected("tree/0a1b2c", disp, valid, nocc, atol)]


def write_spring(root: Path) -> list[Expected]:
    import h5py

    scene = root / "train" / "0004"
    pair(scene / "frame_left" / "frame_left_0012.png", scene / "frame_right" / "frame_right_0012.png")
    disp = known_disparity()
    valid, nocc = masks(False)
    full = np.full((2 * H, 2 * W), 99.0, np.float32)  # the odd rows/columns must not leak into the result
    full[::2, ::2] = np.where(valid, disp, 0.0)
    full[0, 2] = np.nan  # pixel (0, 1) of the image: NaN is invalid too
    (scene / "disp1_left").mkdir(parents=True, exist_ok=True)
    with h5py.File(scene / "disp1_left" / "disp1_left_0012.dsp5", "w") as fh:
        fh.create_dataset("disparity", data=full)
    return [Expected("0004/0012", disp, valid, nocc, 1e-6)]


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def write_dynamicreplica(root: Path) -> list[Expected]:
    """Official layout: gzip JSON annotations with pytorch3d cameras (X_view = X_world R + T)."""
    split = root / "train"
    disp = known_disparity()
    valid, nocc = masks(False)
    f_ndc, baseline = 2.5, 0.2
    fx_px = f_ndc * min(H, W) / 2.0  # ndc_isotropic
    R = _rotation(3)
    centre_left = np.array([0.3, -1.0, 2.0])
    centre_right = centre_left + baseline * R[:, 0]  # along the camera's x axis, as a rig is
    frames = []
    for cam, centre in (("left", centre_left), ("right", centre_right)):
        image(split / f"seqA_{cam}" / "images" / f"seqA_{cam}-0000.png", 20 + (cam == "right"))
        frames.append({
            "sequence_name": "seqA", "frame_number": 0, "frame_timestamp": 0.0, "camera_name": cam,
            "image": {"path": f"seqA_{cam}/images/seqA_{cam}-0000.png", "size": [H, W]},
            "depth": {"path": f"seqA_{cam}/depths/seqA_{cam}_0000.geometric.png", "scale_adjustment": 1.0,
                      "mask_path": None},
            "viewpoint": {"R": R.tolist(), "T": (-centre @ R).tolist(), "focal_length": [f_ndc, f_ndc],
                          "principal_point": [0.0, 0.0], "intrinsics_format": "ndc_isotropic"}})
    depth = np.where(valid, fx_px * baseline / disp, 0.0).astype(np.float16)
    png(split / "seqA_left" / "depths" / "seqA_left_0000.geometric.png", depth.view(np.uint16))
    with gzip.open(split / "frame_annotations_train.jgz", "wt", encoding="utf8") as fh:
        json.dump(frames, fh)
    return [Expected("seqA/000000", disp, valid, nocc, disp * 2.0 ** -10)]


def write_dynamicreplica_png100(root: Path) -> list[Expected]:
    split = root / "train"
    pair(split / "seqB_left" / "images" / "seqB_left-0000.png", split / "seqB_right" / "images" / "seqB_right-0000.png")
    disp = known_disparity()
    valid, nocc = masks(False)
    atol = scaled_png16(split / "seqB_left" / "disparities" / "seqB_left-0000.png", disp, valid, 100.0)
    return [Expected("seqB/seqB_left-0000", disp, valid, nocc, atol)]


def _fsd_rgb(disp: np.ndarray) -> np.ndarray:
    v = np.round(disp.astype(np.float64) * 1000.0).astype(np.int64)
    r, g, b = v // (255 * 255), (v // 255) % 255, v % 255
    return np.stack([b, g, r], axis=-1).astype(np.uint8)  # BGR for OpenCV


def write_fsd(root: Path) -> list[Expected]:
    data = root / "scene_017" / "dataset" / "data"
    pair(data / "left" / "rgb" / "0005.jpg", data / "right" / "rgb" / "0005.jpg")
    disp = known_disparity(250.0)  # large values use the R channel too
    valid, nocc = masks(False)
    png(data / "left" / "disparity" / "0005.png", _fsd_rgb(np.where(valid, disp, 0.0)))
    return [Expected("scene_017/0005", disp, valid, nocc, 5e-4 + 1e-4)]


CARLA_FOCAL = 1385.64


def write_stereocarla(root: Path) -> list[Expected]:
    town = root / "ClearNoon" / "town03"
    image(town / "left" / "rgb" / "000009.png", 0)
    disp54 = known_disparity(2.0)
    valid, nocc = masks(False)
    numerator54 = 54 * CARLA_FOCAL  # baseline and depth in cm
    png(town / "left" / "depth" / "000009.png", np.where(valid, np.round(numerator54 / disp54), 0).astype(np.uint16))
    out = []
    for cm in (10, 54):
        image(town / f"baseline_{cm:03d}" / "rgb" / "000009.png", cm)
        disp = disp54 * (cm / 54.0)
        out.append(Expected(f"ClearNoon/town03/baseline_{cm:03d}/000009", disp, valid, nocc,
                            depth_tolerance(disp, cm * CARLA_FOCAL, 1.0)))
    return out


def _kitti(root: Path, left_dir: str, right_dir: str, occ_dir: str, noc_dir: str, frame: str) -> list[Expected]:
    base = root / "training"
    pair(base / left_dir / f"{frame}_10.png", base / right_dir / f"{frame}_10.png")
    image(base / left_dir / f"{frame}_11.png", 7)  # the second frame of a pair is not a stereo sample
    disp = known_disparity()
    valid, nocc = masks(True)
    atol = scaled_png16(base / occ_dir / f"{frame}_10.png", disp, valid, 256.0)
    scaled_png16(base / noc_dir / f"{frame}_10.png", disp, nocc, 256.0)
    return [Expected(f"{frame}_10", disp, valid, nocc, atol)]


def write_kitti12(root: Path) -> list[Expected]:
    return _kitti(root, "colored_0", "colored_1", "disp_occ", "disp_noc", "000017")


def write_kitti15(root: Path) -> list[Expected]:
    return _kitti(root, "image_2", "image_3", "disp_occ_0", "disp_noc_0", "000046")


def _middlebury_scene(folder: Path, gt: Path, seed: int, disp_name: str = "disp0GT.pfm", mask: bool = True,
                      big_endian: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pair(folder / "im0.png", folder / "im1.png", seed)
    disp = known_disparity(8.0 + seed)
    valid, nocc = masks(mask)
    pfm(gt / disp_name, np.where(valid, disp, np.inf).astype(np.float32), big_endian=big_endian)
    if mask:
        m = np.where(nocc, 255, np.where(valid, 128, 0)).astype(np.uint8)
        png(gt / "mask0nocc.png", m)
    (folder / "calib.txt").write_text("cam0=[15 0 8; 0 15 6; 0 0 1]\nbaseline=193.001\nndisp=64\n")
    return disp, valid, nocc


def write_middlebury(root: Path) -> list[Expected]:
    """MiddEval3 Q and H: resolution H holds Motorcycle, Q holds Piano (selection is tested)."""
    out = []
    for res, scene, seed in (("H", "Motorcycle", 0), ("Q", "Piano", 3)):
        folder = root / "MiddEval3" / f"training{res}" / scene
        disp, valid, nocc = _middlebury_scene(folder, folder, seed, big_endian=res == "Q")
        out.append(Expected(scene, disp, valid, nocc, 1e-6))
    return out


def write_middlebury2014(root: Path) -> list[Expected]:
    folder = root / "Adirondack-perfect"
    disp, valid, nocc = _middlebury_scene(folder, folder, 0, disp_name="disp0.pfm", mask=False)
    image(folder / "im1E.png", 40)
    return [Expected("Adirondack-perfect", disp, valid, nocc, 1e-6)]


def write_eth3d(root: Path) -> list[Expected]:
    """One scene with GT in the separate two_view_training_gt archive, one with GT merged beside the images."""
    out = []
    images = root / "two_view_training"
    for scene, separate, seed in (("delivery_area_1l", True, 0), ("terrains_2s", False, 2)):
        gt = root / "two_view_training_gt" / scene if separate else images / scene
        disp, valid, nocc = _middlebury_scene(images / scene, gt, seed)
        out.append(Expected(scene, disp, valid, nocc, 1e-6))
    return out


# name -> (writer, build_dataset keyword options)
FORMAT_WRITERS = {
    "sceneflow": (write_sceneflow, {}),
    "sintel": (write_sintel, {}),
    "fallingthings": (write_fallingthings, {}),
    "vkitti2": (write_vkitti2, {}),
    "tartanair": (write_tartanair, {}),
    "instereo2k": (write_instereo2k, {}),
    "unrealstereo4k": (write_unrealstereo4k, {}),
    "crestereo": (write_crestereo, {}),
    "spring": (write_spring, {}),
    "dynamicreplica": (write_dynamicreplica, {}),
    "dynamicreplica-png100": (write_dynamicreplica_png100, {}),
    "fsd": (write_fsd, {}),
    "stereocarla": (write_stereocarla, {}),
    "kitti12": (write_kitti12, {"subset": True}),
    "kitti15": (write_kitti15, {"subset": True}),
    "middlebury": (write_middlebury, {"subset": True, "resolution": "H"}),
    "middlebury2014": (write_middlebury2014, {}),
    "eth3d": (write_eth3d, {"subset": True}),
}


# ----------------------------------------------------------------------------- the `list` format's decoders


def write_list_sample(root: Path, decoder: str) -> tuple[Path, Expected, float | None]:
    """One `left right disp` line with GT in the given decoder's encoding: (list file, expected, scale)."""
    pair(root / "img" / "l.png", root / "img" / "r.png")
    disp = known_disparity()
    valid, nocc = masks(False)
    gt = root / "gt" / f"d.{ {'pfm': 'pfm', 'npy': 'npy', 'dsp5': 'dsp5'}.get(decoder, 'png') }"
    scale = None
    if decoder in ("png16", "kitti"):
        scale = 256.0 if decoder == "png16" else None
        atol = scaled_png16(gt, disp, valid, 256.0)
    elif decoder == "png8":
        scale, atol = 4.0, 0.125 + 1e-6
        png(gt, np.where(valid, np.round(disp * 4), 0).astype(np.uint8))
    elif decoder == "pfm":
        atol = 1e-6
        pfm(gt, np.where(valid, disp, np.inf).astype(np.float32), big_endian=True)
    elif decoder == "npy":
        atol = 1e-6
        gt.parent.mkdir(parents=True, exist_ok=True)
        np.save(gt, np.where(valid, disp, np.nan).astype(np.float32))
    elif decoder == "float16png":
        atol = disp * 2.0 ** -11 + 1e-6
        png(gt, np.where(valid, disp, 0).astype(np.float16).view(np.uint16))
    elif decoder == "sintel":
        atol = 2.0 ** -15 + 1e-6
        png(gt, _sintel_rgb(np.where(valid, disp, 0)))
    elif decoder == "fsd":
        atol = 6e-4
        png(gt, _fsd_rgb(np.where(valid, disp, 0)))
    elif decoder == "dsp5":
        import h5py
        atol = 1e-6
        full = np.full((2 * H, 2 * W), 77.0, np.float32)
        full[::2, ::2] = np.where(valid, disp, 0)
        gt.parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(gt, "w") as fh:
            fh.create_dataset("disparity", data=full)
    else:
        raise ValueError(decoder)
    listed = root / "lists" / "train.txt"
    listed.parent.mkdir(parents=True, exist_ok=True)
    listed.write_text(f"# left right disp\n../img/l.png ../img/r.png {gt}\n")
    return listed, Expected("../img/l", disp, valid, nocc, atol), scale
