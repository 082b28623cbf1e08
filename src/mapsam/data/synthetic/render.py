"""OpenGL rendering of a synthetic scene (ModernGL on a headless EGL context, Mesa llvmpipe).

Why this renderer: measured on the 2-core machine, pybullet's TinyRenderer took ~97 ms for a
640x480 frame of 150 boxes, with nearest-texel textures and a fixed, faint (20 %) shadow; the
same scene through OpenGL (llvmpipe) took ~11 ms with readback, with mipmapped textures and
shaders for several shadowed lights. llvmpipe's multisampling costs ~2.5x the frame, so there
is none: the sensor model's lens blur softens edges instead. Mesa's software rasteriser is
forced by default, so a scene renders byte-identically on any machine with the same Mesa.

One draw call per pass over a static vertex buffer:
- shadow pass (once per scene): depth maps of every ceiling lamp (6 cube faces in an atlas)
  and of the sun (orthographic), without lamp fixtures and window views, so light gets out
  of a lamp and sunlight falls through a window;
- colour pass: textured Blinn-Phong with shadowed point lights, a sun and a hemisphere
  ambient, exposure and a soft tone curve; emissive materials (lamps, window views) are unlit;
- geometry pass (exact, no blending): instance ids, camera z (metres) and world normals.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from mapsam.camera import Size
from mapsam.errors import InputError

MAX_LIGHTS = 4
SHADOW_SIZE = 512
SUN_SHADOW_SIZE = 1024
NEAR, FAR = 0.05, 30.0
SHADOW_NEAR = 0.02

_VERTEX = """
#version 330
uniform mat4 u_mvp;
uniform mat4 u_view;
in vec3 in_pos;
in vec3 in_nrm;
in vec2 in_uv;
in float in_mat;
in int in_inst;
out vec3 v_world;
out vec3 v_nrm;
out vec2 v_uv;
out float v_z;
flat out int v_mat;
flat out int v_inst;
invariant gl_Position;  // the depth pre-pass and the colour pass must agree exactly
void main() {
    gl_Position = u_mvp * vec4(in_pos, 1.0);
    v_world = in_pos;
    v_nrm = in_nrm;
    v_uv = in_uv;
    v_z = (u_view * vec4(in_pos, 1.0)).z;
    v_mat = int(in_mat + 0.5);
    v_inst = in_inst;
}
"""

_GEOMETRY_FRAGMENT = """
#version 330
in vec3 v_world;
in vec3 v_nrm;
in float v_z;
flat in int v_inst;
layout(location = 0) out int f_inst;
layout(location = 1) out float f_z;
layout(location = 2) out vec4 f_nrm;
void main() {
    f_inst = v_inst;
    f_z = v_z;
    f_nrm = vec4(normalize(v_nrm), 0.0);
}
"""

_SHADOW_FRAGMENT = """
#version 330
uniform sampler2D u_mats;
flat in int v_mat;
void main() {
    if (texelFetch(u_mats, ivec2(2, v_mat), 0).x < 0.5) discard;
}
"""

_DEPTH_FRAGMENT = """
#version 330
void main() {}
"""

_COLOR_FRAGMENT = """
#version 330
#define MAX_LIGHTS %(max_lights)d
#define N_LIGHTS %(n_lights)d
#define HAS_SUN %(has_sun)d
uniform sampler2DArray u_tex;
uniform sampler2D u_mats;
uniform sampler2DShadow u_atlas;
uniform sampler2DShadow u_sun_map;
uniform vec3 u_lpos[MAX_LIGHTS];
uniform vec3 u_lcol[MAX_LIGHTS];
uniform mat3 u_face[6];
uniform vec2 u_depth_ab;
uniform vec3 u_sun_dir;
uniform vec3 u_sun_col;
uniform mat4 u_sun_mat;
uniform vec3 u_amb_up;
uniform vec3 u_amb_down;
uniform vec3 u_cam;
uniform float u_shadow_floor;
uniform vec3 u_gain;
in vec3 v_world;
in vec3 v_nrm;
in vec2 v_uv;
flat in int v_mat;
out vec4 f_col;

float point_visibility(int i, vec3 d) {
    vec3 a = abs(d);
    int f = a.x >= a.y && a.x >= a.z ? (d.x > 0.0 ? 0 : 1)
          : (a.y >= a.z ? (d.y > 0.0 ? 2 : 3) : (d.z > 0.0 ? 4 : 5));
    vec3 c = u_face[f] * d;
    vec2 st = clamp(vec2(0.5 + 0.5 * c.x / c.z, 0.5 - 0.5 * c.y / c.z), 0.002, 0.998);
    float z = c.z - 0.01 - 0.01 * c.z;
    float depth = 0.5 + 0.5 * (u_depth_ab.x + u_depth_ab.y / z);
    vec2 cell = vec2(1.0 / 6.0, 1.0 / float(MAX_LIGHTS));
    return texture(u_atlas, vec3((vec2(float(f), float(i)) + st) * cell, depth));
}

void main() {
    vec4 a = texelFetch(u_mats, ivec2(0, v_mat), 0);
    vec4 b = texelFetch(u_mats, ivec2(1, v_mat), 0);
    vec3 albedo = texture(u_tex, vec3(v_uv / b.x, a.w)).rgb;
    albedo = albedo * albedo * a.rgb;  // sRGB texels to linear (gamma 2), times the tint
    vec3 n = normalize(v_nrm);
    vec3 V = normalize(u_cam - v_world);
    n = dot(n, V) < 0.0 ? -n : n;
    vec3 col = albedo * mix(u_amb_down, u_amb_up, 0.5 + 0.5 * n.z);
    vec3 p = v_world + n * 0.02;  // normal offset against shadow acne
    // constant trip counts and no branches: llvmpipe shades 8 pixels per instruction
    for (int i = 0; i < N_LIGHTS; ++i) {
        vec3 L = u_lpos[i] - v_world;
        float d2 = dot(L, L);
        L *= inversesqrt(d2);
        float ndl = max(dot(n, L), 0.0);
        float h = max(dot(n, normalize(L + V)), 0.0);
        h *= h; h *= h; h *= h; h *= h; h *= h;  // Blinn-Phong lobe, exponent 32
        float vis = mix(u_shadow_floor, 1.0, point_visibility(i, p - u_lpos[i]));
        col += u_lcol[i] * (vis * ndl / (d2 + 0.3)) * (albedo + b.y * h);
    }
#if HAS_SUN
    vec4 c = u_sun_mat * vec4(p, 1.0);
    float sdl = max(dot(n, u_sun_dir), 0.0);
    float vis = texture(u_sun_map, vec3(c.xy * 0.5 + 0.5, c.z * 0.5 + 0.5 - 0.002));
    float hs = max(dot(n, normalize(u_sun_dir + V)), 0.0);
    hs *= hs; hs *= hs; hs *= hs; hs *= hs; hs *= hs;
    col += u_sun_col * (vis * sdl) * (albedo + b.y * hs);
#endif
    col = b.w > 0.0 ? albedo * b.w : col;  // emissive: lamps, the view through windows
    col = 1.0 - exp(-col * u_gain);  // exposure and white balance, with a soft shoulder
    f_col = vec4(sqrt(col), 1.0);  // back to display gamma
}
"""


@dataclass(frozen=True)
class Lighting:
    """Lights of a scene: ceiling lamps (point lights), a sun through the windows, ambient."""

    lamp_positions: np.ndarray  # (L, 3) world
    lamp_colors: np.ndarray  # (L, 3) linear RGB x intensity (W-ish at 1 m)
    sun_direction: np.ndarray  # (3,) unit vector towards the sun
    sun_color: np.ndarray  # (3,) linear RGB x intensity (0 = no sun)
    ambient_up: np.ndarray  # (3,) ambient seen by upward-facing surfaces
    ambient_down: np.ndarray  # (3,) ambient seen by downward-facing surfaces
    shadow_floor: float = 0.15  # fraction of a lamp's light that still reaches shadowed points


@dataclass
class RenderOutput:
    """One camera's images. Colour is tone-mapped; ``instance`` / ``z`` / ``normal`` are exact."""

    color: np.ndarray | None  # (H, W, 3) uint8 display RGB
    instance: np.ndarray  # (H, W) int32, 0 = nothing
    z: np.ndarray  # (H, W) float32 camera z in metres, 0 = nothing
    normal: np.ndarray  # (H, W, 3) float32 world normals


def opencv_projection(
    K: np.ndarray, size: Size, near: float = NEAR, far: float = FAR
) -> np.ndarray:
    """OpenGL clip matrix for OpenCV camera coordinates (x right, y down, z forward) and K.

    Pixel centres sit at integer coordinates (mapsam.camera), i.e. at window x = u + 0.5; image
    rows grow downwards, so the rendered buffer is flipped vertically on readback.
    """
    w, h = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0], P[0, 2] = 2 * fx / w, 2 * (cx + 0.5) / w - 1
    P[1, 1], P[1, 2] = -2 * fy / h, 1 - 2 * (cy + 0.5) / h
    P[2, 2], P[2, 3] = (far + near) / (far - near), -2 * far * near / (far - near)
    P[3, 2] = 1
    return P


def look_rotation(forward: np.ndarray, up: np.ndarray) -> np.ndarray:
    """3x3 camera-to-world rotation whose columns are OpenCV's x (right), y (down), z (forward)."""
    f = forward / np.linalg.norm(forward)
    right = np.cross(f, up)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(f, right), f], 1)


_CUBE_FACES = [
    ((1, 0, 0), (0, 0, 1)),
    ((-1, 0, 0), (0, 0, 1)),
    ((0, 1, 0), (0, 0, 1)),
    ((0, -1, 0), (0, 0, 1)),
    ((0, 0, 1), (0, 1, 0)),
    ((0, 0, -1), (0, 1, 0)),
]
"""Forward and up of each cube face, in the order the shader picks them by major axis."""


def _ensure_software_gl() -> None:
    """Use Mesa's llvmpipe unless the user chose otherwise: same bytes on every machine."""
    os.environ.setdefault("LIBGL_ALWAYS_SOFTWARE", "1")
    os.environ.setdefault("GALLIUM_DRIVER", "llvmpipe")
    mesa = "/usr/share/glvnd/egl_vendor.d/50_mesa.json"
    if os.path.exists(mesa):
        os.environ.setdefault("__EGL_VENDOR_LIBRARY_FILENAMES", mesa)


def _load_triton_first() -> None:
    """Import triton (bundled with torch) before Mesa loads its LLVM.

    Both carry an LLVM; once llvmpipe's libLLVM is in the process, importing triton later
    (torch._dynamo and torchvision do) crashes with a segmentation fault. In the other order
    both work, and the renderer's bytes do not change (checked).
    """
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


def create_context():
    """A headless OpenGL 3.3+ context (EGL), with a clear error where none can be made."""
    _ensure_software_gl()
    _load_triton_first()
    import moderngl

    error = None
    # versioned names first: the runtime packages ship only those (no -dev symlinks)
    for libs in ({"libgl": "libGL.so.1", "libegl": "libEGL.so.1"}, {}):
        try:
            return moderngl.create_standalone_context(backend="egl", require=330, **libs)
        except Exception as e:  # glcontext raises plain Exceptions for missing libraries
            error = e
    raise InputError(
        "the synthetic renderer needs a headless OpenGL context (EGL + Mesa); on Debian or "
        f"Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri ({error})"
    )


class SceneRenderer:
    """Renders one static scene from many cameras; shadow maps are made once, at construction."""

    def __init__(
        self,
        vertices: np.ndarray,
        instances: np.ndarray,
        textures: np.ndarray,
        materials: np.ndarray,
        lighting: Lighting,
        room_bounds: tuple[np.ndarray, np.ndarray],
    ) -> None:
        import moderngl

        self._mgl = moderngl
        ctx = self.ctx = create_context()
        self._geometry = ctx.program(vertex_shader=_VERTEX, fragment_shader=_GEOMETRY_FRAGMENT)
        self._shadow = ctx.program(vertex_shader=_VERTEX, fragment_shader=_SHADOW_FRAGMENT)
        self._depth = ctx.program(vertex_shader=_VERTEX, fragment_shader=_DEPTH_FRAGMENT)
        n_lights = min(len(lighting.lamp_positions), MAX_LIGHTS)
        defines = {
            "max_lights": MAX_LIGHTS,
            "n_lights": n_lights,
            "has_sun": int(np.any(lighting.sun_color > 0)),
        }
        self._color = ctx.program(vertex_shader=_VERTEX, fragment_shader=_COLOR_FRAGMENT % defines)
        self._vbo = ctx.buffer(np.ascontiguousarray(vertices, dtype=np.float32).tobytes())
        self._ibo = ctx.buffer(np.ascontiguousarray(instances, dtype=np.int32).tobytes())
        layout = [
            (self._vbo, "3f 3f 2f 1f", "in_pos", "in_nrm", "in_uv", "in_mat"),
            (self._ibo, "1i", "in_inst"),
        ]
        self._vaos = {
            name: ctx.vertex_array(prog, layout, skip_errors=True)
            for name, prog in (
                ("g", self._geometry),
                ("s", self._shadow),
                ("d", self._depth),
                ("c", self._color),
            )
        }

        n_layers = textures.shape[0]
        self._tex = ctx.texture_array(
            (textures.shape[2], textures.shape[1], n_layers), 3, np.ascontiguousarray(textures)
        )
        self._tex.build_mipmaps()
        self._tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        self._tex.anisotropy = 2.0
        self._mats = ctx.texture(
            (materials.shape[1], materials.shape[0]),
            4,
            np.ascontiguousarray(materials, dtype=np.float32),
            dtype="f4",
        )
        self._mats.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.lighting = lighting
        self._make_shadow_maps(room_bounds)
        self._fbos: dict = {}

    # -- shadows -----------------------------------------------------------------------------
    def _make_shadow_maps(self, bounds: tuple[np.ndarray, np.ndarray]) -> None:
        ctx, mgl, lt = self.ctx, self._mgl, self.lighting
        ctx.enable(mgl.DEPTH_TEST)
        ctx.disable(mgl.CULL_FACE)
        self._mats.use(1)
        self._shadow["u_mats"].value = 1
        S = SHADOW_SIZE
        self._atlas = self._shadow_texture((6 * S, MAX_LIGHTS * S))
        fbo = ctx.framebuffer(depth_attachment=self._atlas)
        fbo.use()
        fbo.clear(depth=1.0)
        K = np.array([[S / 2, 0, (S - 1) / 2], [0, S / 2, (S - 1) / 2], [0, 0, 1]])
        P = opencv_projection(K, (S, S), near=SHADOW_NEAR)
        self._depth_ab = (P[2, 2], P[2, 3])
        self._face_rot = [
            look_rotation(np.array(f, float), np.array(u, float)).T for f, u in _CUBE_FACES
        ]
        for i, pos in enumerate(lt.lamp_positions[:MAX_LIGHTS]):
            for f, R in enumerate(self._face_rot):
                V = np.eye(4)
                V[:3, :3] = R
                V[:3, 3] = -R @ pos
                self._set_matrices(self._shadow, P @ V, V)
                fbo.viewport = (f * S, i * S, S, S)
                self._vaos["s"].render()
        fbo.release()
        # the sun: an orthographic map over the room, looking along -sun_direction
        self._sun_map = self._shadow_texture((SUN_SHADOW_SIZE, SUN_SHADOW_SIZE))
        self._sun_mat = np.diag([0.0, 0.0, 0.0, 1.0])  # maps everything to one lit texel
        sfbo = ctx.framebuffer(depth_attachment=self._sun_map)
        sfbo.use()
        sfbo.clear(depth=1.0)
        if np.any(lt.sun_color > 0):
            lo, hi = bounds
            radius = float(np.linalg.norm(hi - lo)) / 2 + 0.5
            d = lt.sun_direction / np.linalg.norm(lt.sun_direction)
            origin = (lo + hi) / 2 + d * (radius + 1.0)
            up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
            V = np.eye(4)
            V[:3, :3] = look_rotation(-d, up).T
            V[:3, 3] = -V[:3, :3] @ origin
            ortho = np.diag([1 / radius, -1 / radius, 1 / (radius + 1.0), 1.0])
            ortho[2, 3] = -1.0  # camera z in [0, 2 (radius + 1)] -> [-1, 1]
            self._sun_mat = ortho @ V
            self._set_matrices(self._shadow, self._sun_mat, V)
            self._vaos["s"].render()
        sfbo.release()

    def _shadow_texture(self, size: Size):
        tex = self.ctx.depth_texture(size)
        tex.compare_func = "<="
        tex.filter = (self._mgl.LINEAR, self._mgl.LINEAR)  # hardware 2x2 percentage-closer
        return tex

    @staticmethod
    def _set_matrices(prog, mvp: np.ndarray, view: np.ndarray) -> None:
        prog["u_mvp"].write(mvp.T.astype("f4").tobytes())
        if "u_view" in prog:
            prog["u_view"].write(view.T.astype("f4").tobytes())

    # -- frames ------------------------------------------------------------------------------
    def _targets(self, size: Size) -> dict:
        """Framebuffers of one image size (renderbuffers: llvmpipe fills them fastest)."""
        if size not in self._fbos:
            ctx = self.ctx
            geometry = [
                ctx.renderbuffer(size, 1, dtype="i4"),
                ctx.renderbuffer(size, 1, dtype="f4"),
                ctx.renderbuffer(size, 4, dtype="f4"),
            ]
            self._fbos[size] = {
                "geometry": ctx.framebuffer(geometry, ctx.depth_renderbuffer(size)),
                "color": ctx.framebuffer([ctx.renderbuffer(size, 4)], ctx.depth_renderbuffer(size)),
            }
        return self._fbos[size]

    def render(
        self,
        pose: np.ndarray,
        K: np.ndarray,
        size: Size,
        gain: np.ndarray | None = None,
        color: bool = True,
    ) -> RenderOutput:
        """Render the camera ``pose`` (camera-to-world, OpenCV axes) with intrinsics ``K``.

        ``gain`` (RGB) is the camera's exposure times white balance, applied before the tone
        curve, so that exposure changes saturate highlights the way a sensor does.
        """
        mgl, ctx = self._mgl, self.ctx
        fbos = self._targets(size)
        V = np.linalg.inv(pose)
        mvp = opencv_projection(K, size) @ V
        ctx.enable(mgl.DEPTH_TEST)
        ctx.disable(mgl.CULL_FACE)
        w, h = size
        rgb = None
        if color:
            fbo = fbos["color"]
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
            # depth pre-pass: each pixel is then shaded once, whatever the draw order (-20 %)
            fbo.color_mask = (False, False, False, False)
            self._set_matrices(self._depth, mvp, V)
            self._vaos["d"].render()
            fbo.color_mask = (True, True, True, True)
            ctx.depth_func = "<="
            self._setup_color(pose, mvp, V, np.ones(3) if gain is None else np.asarray(gain))
            self._vaos["c"].render()
            ctx.depth_func = "<"
            rgb = np.frombuffer(fbo.read(components=3), np.uint8).reshape(h, w, 3)[::-1]
        fbo = fbos["geometry"]
        self._set_matrices(self._geometry, mvp, V)
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self._vaos["g"].render()
        inst = np.frombuffer(fbo.read(components=1, attachment=0, dtype="i4"), np.int32)
        z = np.frombuffer(fbo.read(components=1, attachment=1, dtype="f4"), np.float32)
        nrm = np.frombuffer(fbo.read(components=3, attachment=2, dtype="f4"), np.float32)
        return RenderOutput(
            color=None if rgb is None else np.ascontiguousarray(rgb),
            instance=np.ascontiguousarray(inst.reshape(h, w)[::-1]),
            z=np.ascontiguousarray(z.reshape(h, w)[::-1]),
            normal=np.ascontiguousarray(nrm.reshape(h, w, 3)[::-1]),
        )

    def _setup_color(self, pose: np.ndarray, mvp: np.ndarray, V: np.ndarray, gain) -> None:
        prog, lt = self._color, self.lighting
        self._set_matrices(prog, mvp, V)
        for unit, tex in enumerate((self._tex, self._mats, self._atlas, self._sun_map)):
            tex.use(unit)
        n = min(len(lt.lamp_positions), MAX_LIGHTS)
        pos = np.zeros((MAX_LIGHTS, 3), np.float32)
        col = np.zeros((MAX_LIGHTS, 3), np.float32)
        pos[:n], col[:n] = lt.lamp_positions[:n], lt.lamp_colors[:n]
        values = {
            "u_tex": 0,
            "u_mats": 1,
            "u_atlas": 2,
            "u_sun_map": 3,
            "u_lpos": pos,
            "u_lcol": col,
            "u_face": np.stack([R.T for R in self._face_rot]),  # column-major mat3
            "u_depth_ab": np.array(self._depth_ab),
            "u_sun_dir": lt.sun_direction / np.linalg.norm(lt.sun_direction),
            "u_sun_col": lt.sun_color,
            "u_sun_mat": self._sun_mat.T,
            "u_amb_up": lt.ambient_up,
            "u_amb_down": lt.ambient_down,
            "u_cam": pose[:3, 3],
            "u_shadow_floor": float(lt.shadow_floor),
            "u_gain": gain,
        }
        for name, value in values.items():
            if name not in prog:
                continue  # optimised away by the GLSL compiler
            if isinstance(value, np.ndarray):
                u = prog[name]  # the compiler may shorten an array whose tail is unused
                flat = np.ascontiguousarray(value, dtype=np.float32).reshape(-1, u.dimension)
                prog[name].write(flat[: u.array_length].tobytes())
            else:
                prog[name].value = value

    def close(self) -> None:
        self.ctx.release()
