"""Build a MuJoCo world (``mujoco.MjSpec``) from imported mesh parts: no XML templating.

Every scene mesh becomes a VISUAL-ONLY geom (contype = conaffinity = 0, group 0) in the world
body: MuJoCo would collide a mesh as its convex hull, which turns a room into a solid block, so the
robot's motion is instead constrained by the walkable grid (see :mod:`traj_vln_mj.scene.walkable`).
A collision plane ``floor`` at ``floor_z`` is always added so the robot can stand; it is drawn
(group 0, checker texture) only when the scene has no floor of its own, else hidden in group 3.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from traj_vln_mj.scene.mesh_import import MeshPart

SCENE_GEOM_PREFIX = "scene/"


def _add_texture(spec: mujoco.MjSpec, name: str, image: np.ndarray) -> None:
    """Add a 2D RGB texture from an (H, W, 3) uint8 array (row 0 = first row, MuJoCo v = 0)."""
    img = np.ascontiguousarray(image[..., :3], dtype=np.uint8)
    tex = spec.add_texture(
        name=name,
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        width=int(img.shape[1]),
        height=int(img.shape[0]),
        nchannel=3,
    )
    tex.data = img.tobytes()


def add_parts(
    spec: mujoco.MjSpec, parts: Sequence[MeshPart], prefix: str = SCENE_GEOM_PREFIX, group: int = 0
) -> None:
    """Add mesh parts as visual-only world geoms with materials/textures to ``spec``."""
    tex_names: dict[int, str] = {}
    for i, p in enumerate(parts):
        mat = spec.add_material(
            name=f"{prefix}mat{i}", rgba=list(p.rgba), specular=0.1, shininess=0.1
        )
        if p.texture is not None and p.texcoords is not None:
            if id(p.texture) not in tex_names:
                tex_names[id(p.texture)] = f"{prefix}tex{len(tex_names)}"
                _add_texture(spec, tex_names[id(p.texture)], p.texture)
            mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex_names[id(p.texture)]
        mesh = spec.add_mesh(name=f"{prefix}mesh{i}")
        mesh.uservert = np.asarray(p.vertices, np.float32).ravel()
        mesh.userface = np.asarray(p.faces, np.int32).ravel()
        if p.texcoords is not None and p.texture is not None:
            mesh.usertexcoord = np.asarray(p.texcoords, np.float32).ravel()
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL  # open surfaces have no volume
        mesh.maxhullvert = 4  # never collided; keep the (unused) hull tiny
        spec.worldbody.add_geom(
            name=f"{prefix}geom{i}",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=mesh.name,
            material=mat.name,
            contype=0,
            conaffinity=0,
            group=group,
            mass=0.0,
            density=0.0,
        )


def add_floor_plane(
    spec: mujoco.MjSpec,
    floor_z: float,
    center_xy: Sequence[float],
    half_size_xy: Sequence[float],
    visible: bool,
) -> None:
    """Add the collision plane ``floor`` (z = floor_z, m); drawn with a checker if ``visible``."""
    kwargs = {}
    if visible:
        spec.add_texture(
            name="floor/checker",
            type=mujoco.mjtTexture.mjTEXTURE_2D,
            builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
            width=256,
            height=256,
            rgb1=[0.55, 0.55, 0.52],
            rgb2=[0.4, 0.4, 0.38],
            mark=mujoco.mjtMark.mjMARK_EDGE,
            markrgb=[0.3, 0.3, 0.3],
        )
        mat = spec.add_material(name="floor/mat", texrepeat=[1, 1], texuniform=True)
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor/checker"
        kwargs["material"] = "floor/mat"
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[float(center_xy[0]), float(center_xy[1]), float(floor_z)],
        size=[float(half_size_xy[0]), float(half_size_xy[1]), 0.1],
        group=0 if visible else 3,
        contype=1,
        conaffinity=1,
        **kwargs,
    )


def add_lights(spec: mujoco.MjSpec, bounds: np.ndarray, ceiling_z: float) -> None:
    """Headlight plus a few shadowless ceiling lights spread over the scene AABB (world m)."""
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
    for k, (fx, fy) in enumerate(((0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75))):
        pos = [lo[0] + fx * (hi[0] - lo[0]), lo[1] + fy * (hi[1] - lo[1]), ceiling_z]
        spec.worldbody.add_light(
            name=f"scene/light{k}",
            pos=pos,
            dir=[0, 0, -1],
            diffuse=[0.3, 0.3, 0.3],
            castshadow=False,
            type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
            if k == 0
            else mujoco.mjtLightType.mjLIGHT_SPOT,
            cutoff=80.0,
            attenuation=[1.0, 0.0, 0.0],
        )


def build_world_spec(
    parts: Sequence[MeshPart], floor_z: float, has_floor: bool, model_name: str = "scene"
) -> mujoco.MjSpec:
    """A fresh MjSpec with the scene meshes, floor plane, lights and visual settings."""
    spec = mujoco.MjSpec()
    spec.modelname = model_name
    spec.compiler.degree = False
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960
    spec.visual.quality.shadowsize = 0
    add_parts(spec, parts)
    lo = np.min([p.vertices.min(0) for p in parts], axis=0) if parts else np.full(3, -5.0)
    hi = np.max([p.vertices.max(0) for p in parts], axis=0) if parts else np.full(3, 5.0)
    bounds = np.stack([lo, hi])
    center = (lo[:2] + hi[:2]) / 2
    half = np.maximum((hi[:2] - lo[:2]) / 2 + 2.0, 5.0)
    add_floor_plane(spec, floor_z, center, half, visible=not has_floor)
    add_lights(spec, bounds, ceiling_z=max(float(hi[2]) - 0.05, floor_z + 2.0))
    return spec
