"""vat as a user installs it: one OpenCV with the features vat uses, and a wheel that runs
outside the checkout (configs and scenes are package data)."""
import shutil
import subprocess
import sys
import tomllib

import pytest

from conftest import REPO


def test_one_opencv_with_the_features_vat_uses():
    """rapidocr pulls opencv-python-headless, which would shadow the contrib build."""
    from importlib import metadata
    names = {d.metadata["Name"].lower() for d in metadata.distributions()}
    opencvs = sorted(n for n in names if n.startswith("opencv"))
    assert opencvs == ["opencv-contrib-python-headless"], opencvs
    import cv2
    cv2.SIFT_create()
    cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11))
    assert hasattr(cv2.fisheye, "initUndistortRectifyMap") and hasattr(cv2.dnn, "NMSBoxes")


def test_the_package_list_names_every_package():
    """pyproject lists the packages (configs/ is mapped to vat.configs): none may be missing."""
    from setuptools import find_packages
    listed = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    found = set(find_packages(str(REPO), include=["vat", "vat.*"]))
    assert found | {"vat.configs", "vat.configs.scenes"} == set(listed)


def test_a_wheel_runs_outside_the_checkout(tmp_path):
    pytest.importorskip("setuptools")
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    shutil.copytree(REPO / "vat", src / "vat", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(REPO / "configs", src / "configs")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                        str(tmp_path / "dist"), str(src)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    wheel = next((tmp_path / "dist").glob("vat-*.whl"))
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True)
    code = ("import vat, vat.config as c\n"
            "from vat.simulate.scene import load_scene\n"
            f"assert vat.__file__.startswith({str(site)!r}), vat.__file__\n"
            "scene = load_scene(c.scene_path('thesis_sunny'))\n"
            "assert c.load_config('sort').track.tracker == 'sort'\n"
            "assert c.configs_dir().parent.name == 'vat'\n"
            "from vat.detect import SHIPPED_MODEL\n"
            "assert SHIPPED_MODEL.is_file()\n"
            "print('ok', len(scene.containers))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                       env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok 5"
