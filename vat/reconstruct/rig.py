"""The survey as a pycolmap Reconstruction: its rig, cameras, frames and images, with the
survey's poses (no points yet)."""
from __future__ import annotations

from ..geometry import camera_model_name, invert_T
from ..survey import Survey


def build_rig_reconstruction(survey: Survey, ref_sensor: str = "c2"):
    """A pycolmap Reconstruction holding the survey's rig, cameras, frames and images (no
    points); returns (reconstruction, {(frame index, cam): image_id}, {cam: camera_id})."""
    import pycolmap
    rec = pycolmap.Reconstruction()
    names = list(survey.cameras)
    ref = ref_sensor if ref_sensor in survey.cameras else names[0]
    cam_ids = {}
    for k, name in enumerate(names, start=1):
        c = survey.cameras[name].camera
        params = list(c.params)
        params[2] += 0.5  # COLMAP: pixel centres at +0.5 (vat/OpenCV: at integers)
        params[3] += 0.5
        rec.add_camera(pycolmap.Camera(model=camera_model_name(c), width=c.width, height=c.height,
                                       params=params, camera_id=k))
        cam_ids[name] = k
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cam_ids[ref]))
    T_body_ref = survey.cameras[ref].T_body_camera
    for name in names:
        if name == ref:
            continue
        s_from_r = invert_T(survey.cameras[name].T_body_camera) @ T_body_ref
        rig.add_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cam_ids[name]),
                       pycolmap.Rigid3d(s_from_r[:3, :]))
    rec.add_rig(rig)
    image_ids = {}
    next_id = 1
    for fid, fr in enumerate(survey.frames, start=1):
        if not fr.images:
            continue
        frame = pycolmap.Frame(frame_id=fid, rig_id=1)
        frame.rig_from_world = pycolmap.Rigid3d(invert_T(fr.T_vision_body @ T_body_ref)[:3, :])
        cams_here = [c for c in names if c in fr.images]
        for c in cams_here:
            frame.add_data_id(pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cam_ids[c]), next_id + cams_here.index(c)))
        rec.add_frame(frame)
        for c in cams_here:
            rec.add_image(pycolmap.Image(name=fr.images[c], camera_id=cam_ids[c], image_id=next_id, frame_id=fid))
            image_ids[(fr.index, c)] = next_id
            next_id += 1
        rec.register_frame(fid)
    return rec, image_ids, cam_ids
