"""The demo's native writers: each stand-in written in its real dataset's layout and encoding (KITTI 16-bit PNG
/256 with sparse GT, MiddEval3 PFM with inf and mask0nocc, FoundationStereo RGB packing, depth maps for the
depth-based sets, ...), so that the demo reads them through the project's real loaders. `WRITERS[format]`
writes sample `i` of a rendered scene under a root."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from stereo.datasets.families.eth3d import ETH3D_SCENES
from stereo.datasets.families.middlebury import MIDDEVAL3_SCENES
from stereo.datasets.synthetic import RenderedScene, SceneParams
from stereo.io import write_pfm, write_png16

DISPARITY_SCALE = 0.25     # every disparity of the paper's table times this (see `corpus`)


def _rgb(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    if path.suffix == ".jpg":  # the format's own JPEGs, kept close to lossless (no chroma subsampling)
        params = [cv2.IMWRITE_JPEG_QUALITY, 97]
        if hasattr(cv2, "IMWRITE_JPEG_SAMPLING_FACTOR"):
            params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    if not cv2.imwrite(str(path), np.ascontiguousarray(img[..., ::-1]), params):
        raise OSError(f"cannot write {path}")


def _gray(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img.astype(np.uint8)):
        raise OSError(f"cannot write {path}")


def _fixed(disp: np.ndarray, valid: np.ndarray, scale: float) -> np.ndarray:
    """Disparity × scale as uint16, 0 where there is no GT (KITTI /256, InStereo2K /100, CREStereo /32)."""
    return np.where(valid, np.clip(np.rint(disp * scale), 1, 65535), 0).astype(np.uint16)


def _depth(disp: np.ndarray, valid: np.ndarray, numerator: float, invalid: float, limit: float = 65534) -> np.ndarray:
    """Depth = numerator / disparity as uint16 (the set's unit), `invalid` where there is no GT."""
    depth = numerator / np.maximum(disp, 1e-6)
    return np.where(valid, np.clip(np.rint(depth), 1, limit), invalid).astype(np.uint16)


def _pfm_inf(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    return np.where(valid, disp, np.inf).astype(np.float32)


def _mask0nocc(scene: RenderedScene, valid: np.ndarray) -> np.ndarray:
    """MiddEval3/ETH3D mask: 255 non-occluded, 128 occluded, 0 no GT."""
    return np.where(valid, np.where(scene.occluded, 128, 255), 0).astype(np.uint8)


def _calib(path: Path, params: SceneParams) -> None:
    f, w, h = params.focal, params.width, params.height
    path.write_text(f"cam0=[{f:.3f} 0 {w / 2:.3f}; 0 {f:.3f} {h / 2:.3f}; 0 0 1]\n"
                    f"cam1=[{f:.3f} 0 {w / 2:.3f}; 0 {f:.3f} {h / 2:.3f}; 0 0 1]\n"
                    f"doffs=0\nbaseline={params.baseline * 1000:.1f}\nwidth={w}\nheight={h}\n"
                    f"ndisp={int(np.ceil(params.disparity.max))}\nvmin={params.disparity.min:.2f}\n"
                    f"vmax={params.disparity.max:.2f}\n")


def _sintel_rgb(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Sintel's RGB disparity: d = R·4 + G/2^6 + B/2^14."""
    d = np.where(valid, disp, 0).astype(np.float64)
    r = np.floor(d / 4.0)
    g = np.floor((d - 4.0 * r) * 64.0)
    b = np.rint((d - 4.0 * r - g / 64.0) * 16384.0)
    return np.stack([r, g, np.minimum(b, 255)], -1).astype(np.uint8)


def _fsd_rgb(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """FoundationStereo's packing: value = round(d·1000) = R·255² + G·255 + B."""
    v = np.where(valid, np.rint(disp * 1000.0), 0).astype(np.int64)
    return np.stack([v // (255 * 255), (v // 255) % 255, v % 255], -1).astype(np.uint8)


def _h5py_available() -> bool:
    try:
        import h5py  # noqa: F401
    except ImportError:
        return False
    return True


Writer = Callable[[Path, int, RenderedScene, SceneParams], None]


def _w_sceneflow(root, i, s, p):
    seq, frame = f"{i // 10:04d}", f"{i % 10:04d}"
    base = root / "FlyingThings3D"
    for view, img in (("left", s.left), ("right", s.right)):
        _rgb(base / "frames_cleanpass" / "TRAIN" / "A" / seq / view / f"{frame}.png", img)
    write_pfm(base / "disparity" / "TRAIN" / "A" / seq / "left" / f"{frame}.pfm", np.where(s.valid, s.disparity, 0))


def _w_kitti(left_dir, right_dir, occ_dir, noc_dir):
    def write(root, i, s, p):
        base, name = root / "training", f"{i:06d}_10.png"
        _rgb(base / left_dir / name, s.left)
        _rgb(base / right_dir / name, s.right)
        write_png16(base / occ_dir / name, _fixed(s.disparity, s.valid, 256.0))
        write_png16(base / noc_dir / name, _fixed(s.disparity, s.nocc, 256.0))
    return write


def _w_middlebury(root, i, s, p):
    folder = root / "MiddEval3" / "trainingH" / MIDDEVAL3_SCENES[i]
    _rgb(folder / "im0.png", s.left)
    _rgb(folder / "im1.png", s.right)
    write_pfm(folder / "disp0GT.pfm", _pfm_inf(s.disparity, s.valid))
    _gray(folder / "mask0nocc.png", _mask0nocc(s, s.valid))
    _calib(folder / "calib.txt", p)


def _w_eth3d(root, i, s, p):
    scene = ETH3D_SCENES[i]
    images, gt = root / "two_view_training" / scene, root / "two_view_training_gt" / scene
    _rgb(images / "im0.png", s.left)
    _rgb(images / "im1.png", s.right)
    _calib(images / "calib.txt", p)
    write_pfm(gt / "disp0GT.pfm", _pfm_inf(s.disparity, s.valid))
    _gray(gt / "mask0nocc.png", _mask0nocc(s, s.valid))


def _w_fsd(root, i, s, p):
    data = root / f"scene_{i // 8:03d}" / "dataset" / "data"
    _rgb(data / "left" / "rgb" / f"{i:04d}.png", s.left)
    _rgb(data / "right" / "rgb" / f"{i:04d}.png", s.right)
    _rgb(data / "left" / "disparity" / f"{i:04d}.png", _fsd_rgb(s.disparity, s.valid))


def _w_stereocarla(root, i, s, p):
    town = root / "ClearNoon" / f"town{i // 16 + 1:02d}"
    _rgb(town / "left" / "rgb" / f"{i:06d}.png", s.left)
    _rgb(town / "baseline_010" / "rgb" / f"{i:06d}.png", s.right)
    write_png16(town / "left" / "depth" / f"{i:06d}.png", _depth(s.disparity, s.valid, 10 * 1385.64, 0))


def _w_tartanair(root, i, s, p):
    traj = root / "demo_env" / "Easy" / f"P{i // 16:03d}"
    _rgb(traj / "image_left" / f"{i:06d}_left.png", s.left)
    _rgb(traj / "image_right" / f"{i:06d}_right.png", s.right)
    (traj / "depth_left").mkdir(parents=True, exist_ok=True)
    depth = np.where(s.valid, 80.0 / np.maximum(s.disparity, 1e-6), np.inf).astype(np.float32)
    np.save(traj / "depth_left" / f"{i:06d}_left_depth.npy", depth)


def _w_crestereo(root, i, s, p):
    folder = root / ("hole", "reflective", "shapenet", "tree")[min(i // 16, 3)]  # names sort in render order
    stem = f"{i:08d}"
    _rgb(folder / f"{stem}_left.jpg", s.left)
    _rgb(folder / f"{stem}_right.jpg", s.right)
    write_png16(folder / f"{stem}_left.disp.png", _fixed(s.disparity, s.valid, 32.0))


def _w_spring(root, i, s, p):
    import h5py
    scene, number = root / "train" / f"{i // 16 + 1:04d}", f"{i % 16 + 1:04d}"
    _rgb(scene / "frame_left" / f"frame_left_{number}.png", s.left)
    _rgb(scene / "frame_right" / f"frame_right_{number}.png", s.right)
    gt = np.where(s.valid, s.disparity, 0).astype(np.float32).repeat(2, 0).repeat(2, 1)  # stored at 2x size
    (scene / "disp1_left").mkdir(parents=True, exist_ok=True)
    with h5py.File(scene / "disp1_left" / f"disp1_left_{number}.dsp5", "w") as fh:
        fh.create_dataset("disparity", data=gt)


def _w_sintel(root, i, s, p):
    rel = Path(f"scene_{i // 16 + 1}") / f"frame_{i % 16 + 1:04d}.png"
    base = root / "training"
    _rgb(base / "clean_left" / rel, s.left)
    _rgb(base / "clean_right" / rel, s.right)
    _rgb(base / "disparities" / rel, _sintel_rgb(s.disparity, s.valid))
    outside = s.out_of_frame
    _gray(base / "occlusions" / rel, np.where(s.occluded & ~outside, 255, 0))
    _gray(base / "outofframe" / rel, np.where(outside, 255, 0))


def _w_fallingthings(root, i, s, p):
    folder = root / "fat" / "mixed" / f"scene_{i // 16:03d}"
    folder.mkdir(parents=True, exist_ok=True)
    camera = folder / "_camera_settings.json"
    if not camera.exists():  # the real fx scaled to the demo's resolution, so depth fits the 16-bit range
        fx = 768.1605 * DISPARITY_SCALE
        camera.write_text(json.dumps({"camera_settings": [{"name": "Left", "intrinsic_settings": {"fx": fx}}]}))
    fx = json.loads(camera.read_text())["camera_settings"][0]["intrinsic_settings"]["fx"]
    _rgb(folder / f"{i:06d}.left.jpg", s.left)
    _rgb(folder / f"{i:06d}.right.jpg", s.right)
    write_png16(folder / f"{i:06d}.left.depth.png", _depth(s.disparity, s.valid, fx * 6.0 * 100.0, 0))


def _w_vkitti2(root, i, s, p):
    frames, number = root / "Scene01" / "clone" / "frames", f"{i:05d}"
    _rgb(frames / "rgb" / "Camera_0" / f"rgb_{number}.jpg", s.left)
    _rgb(frames / "rgb" / "Camera_1" / f"rgb_{number}.jpg", s.right)
    write_png16(frames / "depth" / "Camera_0" / f"depth_{number}.png",
                _depth(s.disparity, s.valid, 725.0087 * 0.532725 * 100.0, 65535))


def _w_instereo2k(root, i, s, p):
    folder = root / "train" / "part1" / f"{i:06d}"
    _rgb(folder / "left.png", s.left)
    _rgb(folder / "right.png", s.right)
    write_png16(folder / "left_disp.png", _fixed(s.disparity, s.valid, 100.0))


def _w_dynamicreplica(root, i, s, p):
    """The pre-converted variant the family reads: <seq>_left/images, <seq>_left/disparities (uint16 / 100)."""
    seq, stem = f"seq{i // 16:03d}", f"{i % 16:06d}"
    base = root / "train"
    _rgb(base / f"{seq}_left" / "images" / f"{seq}_left-{stem}.png", s.left)
    _rgb(base / f"{seq}_right" / "images" / f"{seq}_right-{stem}.png", s.right)
    write_png16(base / f"{seq}_left" / "disparities" / f"{seq}_left-{stem}.png", _fixed(s.disparity, s.valid, 100.0))


def _w_unrealstereo4k(root, i, s, p):
    scene = root / f"{i // 16:05d}"
    _rgb(scene / "Image0" / f"{i:05d}.png", s.left)
    _rgb(scene / "Image1" / f"{i:05d}.png", s.right)
    (scene / "Disp0").mkdir(parents=True, exist_ok=True)
    np.save(scene / "Disp0" / f"{i:05d}.npy", np.where(s.valid, s.disparity, 0).astype(np.float32))


def _w_list(root, i, s, p):
    """Fallback for a format without a writer here: the `list` format with PFM ground truth."""
    _rgb(root / "images" / f"{i:05d}_left.png", s.left)
    _rgb(root / "images" / f"{i:05d}_right.png", s.right)
    write_pfm(root / "images" / f"{i:05d}_disp.pfm", np.where(s.valid, s.disparity, 0))
    with open(root / "list.txt", "a") as fh:
        fh.write(f"images/{i:05d}_left.png images/{i:05d}_right.png images/{i:05d}_disp.pfm\n")


WRITERS: dict[str, Writer] = {
    "sceneflow": _w_sceneflow,
    "kitti12": _w_kitti("colored_0", "colored_1", "disp_occ", "disp_noc"),
    "kitti15": _w_kitti("image_2", "image_3", "disp_occ_0", "disp_noc_0"),
    "middlebury": _w_middlebury, "eth3d": _w_eth3d, "fsd": _w_fsd, "stereocarla": _w_stereocarla,
    "tartanair": _w_tartanair, "crestereo": _w_crestereo, "spring": _w_spring, "sintel": _w_sintel,
    "fallingthings": _w_fallingthings, "vkitti2": _w_vkitti2, "instereo2k": _w_instereo2k,
    "unrealstereo4k": _w_unrealstereo4k, "dynamicreplica": _w_dynamicreplica, "list": _w_list,
}
