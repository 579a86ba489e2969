"""The crowd renderer: instanced GPU skinning with levels of detail and baked animation.

Per frame (DESIGN.md, "Performance model"): :meth:`Renderer.begin_frame` clears and
draws the ground; each :meth:`Renderer.draw` call takes all instances of one mesh,
uploads their bone matrices into the mesh's one RGBA32F bone texture (one upload) --
or, for instances playing baked animation, uploads only their (clip, time) and lets
one GPU pass resolve the baked texture into a bone palette --, frustum-culls and
partitions the instances by level of detail with numpy and issues one instanced draw
per (mesh, level), each preceded by the level's instanced blob shadows;
:meth:`Renderer.end_frame` draws the text line, checks for GL errors and presents.

Typical use::

    with GLContext(640, 480) as gl, Renderer(gl) as r:       # window=True for a window
        mesh = r.add_mesh(build_lods(avatar.mesh, cache=glb_path))
        walk = r.add_baked(bake_clips(avatar.skeleton, avatar.mesh.inverse_bind, clips))
        r.begin_frame(camera)
        r.draw(mesh, instance_matrices(near_pos, near_heading), bones=near_bones)
        r.draw(mesh, instance_matrices(far_pos, far_heading), baked=walk, clip=0, time=t)
        r.text(f"{fps:.0f} fps  {n} characters")
        r.end_frame()
        rgb, depth = r.read_color(), r.read_depth()
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field

import moderngl
import numpy as np

from avatars import SkinnedMesh
from avatars.mesh import vertex_tangents
from avatars.skinning import check_skinning_method
from avatars.srgb import srgb_to_linear

from . import lod as _lod
from .baked import BakedAnimation
from .camera import Camera
from .gl import GLContext, RenderError, ResourceScope, check_error
from .skinning import MATRIX_TEXTURE_WIDTH, TEXELS_PER_MATRIX, matrix_texels

_MAX_TEXTURE_ROWS = 16384
_GL_SRGB8_ALPHA8 = 0x8C43
_ANIM_TEXTURE_WIDTH = 4096
#: Floats per instance record: model matrix (16, column-major), tint (4), anim (4).
INSTANCE_FLOATS = 24
_INSTANCE_FORMAT = "16f 4f 4f/i"
_INSTANCE_ATTRS = ("i_model", "i_tint", "i_anim")


@dataclass(frozen=True)
class RenderSettings:
    """Look of a frame. Colours: ``sky_color`` sRGB (background and fog); the light
    colours are linear intensities. ``sun_direction`` points towards the sun.

    baked_palette: resolve baked animation once per bone per frame on the GPU (a
    fragment pass writing a bone palette) and skin from it like CPU bones; False reads
    the baked texture in the vertex shader, interpolating once per vertex influence.
    Both cost the CPU only the instance attributes; the palette is faster where
    vertices outnumber bones (always, for a character mesh).

    anisotropy: the textures' anisotropic filtering (1: none, up to 16), which keeps
    the detail of surfaces seen at a slant (a body's flanks). None: 16 on a GPU, none
    on a software rasteriser (llvmpipe, softpipe, SwiftShader), where any anisotropy
    takes a slow sampling path: 2x and 16x alike made a frame of a 100- or
    1,000-character crowd 1.5-1.7 times as long on llvmpipe here (29 -> 45 ms, 39 ->
    66 ms). Still pictures (``runtime.preview``) ask for 16.

    skinning: how the vertex shaders blend a vertex's bones (:data:`SKINNING_METHODS`):
    "linear" (linear-blend skinning, what glTF viewers do) or "dual_quaternion" (Kavan
    et al. 2008: twisted and bent joints keep their girth; see
    :mod:`runtime.skinning`). Either applies to every source of bones (CPU matrices,
    baked animation, the baked palette).
    """

    ground: bool = True
    shadows: bool = True
    cull_back_faces: bool = True
    sky_color: tuple = (0.62, 0.75, 0.90)
    sun_direction: tuple = (0.45, 0.80, 0.40)
    sun_color: tuple = (1.45, 1.35, 1.20)
    sky_light: tuple = (0.42, 0.48, 0.58)
    ground_light: tuple = (0.20, 0.18, 0.15)
    fog_density: float = 0.006
    ground_extent: float = 300.0
    ground_albedo: tuple = ((0.42, 0.40, 0.36), (0.30, 0.29, 0.26))   # linear, checker tiles
    shadow_strength: float = 0.55
    text_size: int = 14
    text_color: tuple = (1.0, 1.0, 1.0, 1.0)
    baked_palette: bool = True
    anisotropy: float | None = None
    skinning: str = "linear"

    def __post_init__(self):
        check_skinning_method(self.skinning, RenderError)


#: GL_RENDERER names of software rasterisers (where anisotropic filtering is slow).
SOFTWARE_RASTERISERS = ("llvmpipe", "softpipe", "swiftshader", "swrast")


def texture_anisotropy(ctx: moderngl.Context, settings: RenderSettings) -> float:
    """The anisotropy textures get (:attr:`RenderSettings.anisotropy`), within what the
    driver offers."""
    want = settings.anisotropy
    if want is None:
        name = str(ctx.info.get("GL_RENDERER", "")).lower()
        want = 1.0 if any(s in name for s in SOFTWARE_RASTERISERS) else 16.0
    if isinstance(want, bool) or not isinstance(want, (int, float)) or not np.isfinite(want) or want < 1:
        raise RenderError(f"RenderSettings.anisotropy: expected None or a number >= 1, got {want!r}")
    return float(min(float(want), max(1.0, float(ctx.max_anisotropy))))


@dataclass
class FrameStats:
    """What the last frame drew."""

    draw_calls: int = 0
    instances: int = 0
    culled: int = 0
    vertices: int = 0
    triangles: int = 0
    per_level: dict = field(default_factory=dict)

    def add_level(self, level: int, count: int) -> None:
        self.per_level[level] = self.per_level.get(level, 0) + count


def _set(prog: moderngl.Program, name: str, value) -> None:
    """Set a uniform if the linker kept it."""
    try:
        u = prog[name]
    except KeyError:
        return
    if isinstance(value, np.ndarray) and value.shape == (4, 4):
        u.write(np.ascontiguousarray(value.T, np.float32).tobytes())
    else:
        u.value = value


# -- GPU-side meshes and baked animation ----------------------------------------------


@dataclass
class _Level:
    geometry: moderngl.Buffer     # positions + normals (f4 x 6), rewritable
    attributes: moderngl.Buffer   # uv (2f), colour (4 u8), joints (4 u16), weights (4f)
    indices: moderngl.Buffer
    vertex_count: int
    index_count: int
    influences: int               # 1, 2 or 4: the shader variant that skins this level
    tangents: moderngl.Buffer | None = None   # (V, 4) f4 for a normal map, or None


class _Batch:
    """Instance buffer of one (mesh, level, animation kind) and its vertex arrays."""

    def __init__(self, scope: ResourceScope, level: _Level, skin_prog, shadow_prog, quad):
        self.scope, self.level = scope, level
        self.skin_prog, self.shadow_prog, self.quad = skin_prog, shadow_prog, quad
        self.capacity = 0
        self.buffer = self.skin_vao = self.shadow_vao = None

    def write(self, records: np.ndarray) -> None:
        n = len(records)
        if n > self.capacity:
            for obj in (self.skin_vao, self.shadow_vao, self.buffer):
                if obj is not None:
                    self.scope.forget(obj)
            self.capacity = max(64, 1 << int(math.ceil(math.log2(n))))
            self.buffer = self.scope.buffer(reserve=self.capacity * INSTANCE_FLOATS * 4, dynamic=True)
            lv = self.level
            content = [(lv.geometry, "3f 3f", "a_position", "a_normal"),
                       (lv.attributes, "2f 4f1 4u2 4f", "a_uv", "a_color", "a_joints", "a_weights"),
                       (self.buffer, _INSTANCE_FORMAT, *_INSTANCE_ATTRS)]
            if lv.tangents is not None:
                content.append((lv.tangents, "4f", "a_tangent"))
            self.skin_vao = self.scope.vertex_array(self.skin_prog, content, lv.indices)
            self.shadow_vao = self.scope.vertex_array(self.shadow_prog, [
                (self.quad, "2f", "a_corner"), (self.buffer, "16f 32x/i", "i_model")])
        self.buffer.write(np.ascontiguousarray(records, np.float32).tobytes())


class _FloatRows:
    """An RGBA32F texture ``width`` texels wide that grows (powers of two of rows) as
    needed, optionally with a framebuffer to render into it. Texel i is at
    (i % width, i // width)."""

    def __init__(self, scope: ResourceScope, width: int, renderable: bool = False):
        self.scope, self.width, self.renderable = scope, width, renderable
        self.rows = 0
        self.texture = self.fbo = None

    def ensure(self, texels: int, what: str) -> moderngl.Texture:
        rows = max(1, -(-int(texels) // self.width))
        if rows > _MAX_TEXTURE_ROWS:
            raise RenderError(f"{what} needs {rows} texture rows of {self.width} texels, more than "
                              f"{_MAX_TEXTURE_ROWS}; split the instances over several draws")
        if rows > self.rows:
            for obj in (self.fbo, self.texture):
                if obj is not None:
                    self.scope.forget(obj)
            self.rows = min(_MAX_TEXTURE_ROWS, 1 << int(math.ceil(math.log2(rows))))
            self.texture = self.scope.texture((self.width, self.rows), 4, dtype="f4")
            self.texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
            if self.renderable:
                self.fbo = self.scope.track(self.scope.ctx.framebuffer([self.texture]))
        return self.texture

    def write(self, texels: np.ndarray, what: str) -> moderngl.Texture:
        """Texels (K, 4) into the first rows: whole rows, then the rest of the last."""
        tex = self.ensure(len(texels), what)
        texels = np.ascontiguousarray(texels, np.float32)
        w = self.width
        full, rest = divmod(len(texels), w)
        if full:
            tex.write(texels[: full * w].tobytes(), viewport=(0, 0, w, full))
        if rest:
            tex.write(texels[full * w:].tobytes(), viewport=(0, full, rest, 1))
        return tex


class GpuMesh:
    """A skinned mesh's levels of detail on the GPU, with its bone texture.

    Create with :meth:`Renderer.add_mesh`. ``switch_pixels``: see
    :class:`runtime.lod.LodSettings` (taken from a :class:`runtime.lod.Lods`, or derived
    from the levels' geometric errors).
    """

    def __init__(self, renderer: Renderer, levels, switch_pixels):
        if isinstance(levels, SkinnedMesh):
            levels = [levels]
        if isinstance(levels, _lod.Lods) and switch_pixels is None:
            switch_pixels = levels.switch_pixels
        levels = list(levels)
        if not levels or not all(isinstance(m, SkinnedMesh) for m in levels):
            raise RenderError("add_mesh: expected a SkinnedMesh or a non-empty list of them (levels)")
        j = levels[0].joint_count
        if any(m.joint_count != j for m in levels):
            raise RenderError(f"add_mesh: levels have different joint counts "
                              f"{[m.joint_count for m in levels]}")
        if switch_pixels is None:           # derive them from the levels' geometric errors
            errors = [0.0] + [_lod.geometric_error(levels[0], m) for m in levels[1:]]
            switch_pixels = _lod.switch_pixels_for(errors, _lod.bounding_sphere(levels[0])[1],
                                                   _lod.LodSettings().pixel_error)
        sp = _lod.check_switch_pixels(switch_pixels, len(levels))
        self.renderer = renderer
        self.scope = ResourceScope(renderer.ctx)
        self.meshes = levels
        self.switch_pixels = sp
        self.joint_count = j
        base = levels[0]
        self.base_color = tuple(float(c) for c in base.base_color)
        # glTF MASK: fragments with less alpha are discarded; -1 draws everything (OPAQUE).
        self.alpha_cutoff = -1.0 if base.alpha_cutoff is None else float(base.alpha_cutoff)
        self.double_sided = bool(base.double_sided)
        self.center, self.radius = _lod.bounding_sphere(base)
        low = base.vertices[base.vertices[:, 1] < base.bounds[0, 1] + 0.12 *
                            (base.bounds[1, 1] - base.bounds[0, 1]) + 1e-6]
        lo, hi = (low.min(0), low.max(0)) if len(low) else (base.bounds[0], base.bounds[1])
        self.shadow_center = np.array([0.5 * (lo[0] + hi[0]), 0.0, 0.5 * (lo[2] + hi[2])], np.float32)
        self.shadow_radius = np.maximum(0.5 * (hi[[0, 2]] - lo[[0, 2]]) * 1.6, 0.12).astype(np.float32)
        self.levels = [self._upload_level(m) for m in levels]
        maps = base.maps if base.uv is not None else base.maps.without_images()
        if base.texture is not None and base.uv is not None:
            # sRGB storage: the sampler decodes to linear before filtering (correct
            # mipmaps and bilinear blends), so the shader needs no conversion
            self.texture, self.textured = self._image(base.texture, srgb=True), True
        else:
            self.texture, self.textured = renderer._white, False
        # glTF's normal map (linear storage) and emissive colour x map (sRGB storage).
        self.normal_mapped = maps.normal is not None
        self.normal_map = self._image(maps.normal, srgb=False) if self.normal_mapped else renderer._white
        self.normal_scale = float(maps.normal_scale)
        self.emissive = tuple(float(c) for c in maps.emissive_factor)
        self.glows = any(self.emissive)
        self.emissive_map = (renderer._white if maps.emissive is None
                             else self._image(maps.emissive, srgb=True))
        self._bones = _FloatRows(self.scope, MATRIX_TEXTURE_WIDTH)
        self._palette = _FloatRows(self.scope, MATRIX_TEXTURE_WIDTH, renderable=True)
        self._anim = _FloatRows(self.scope, _ANIM_TEXTURE_WIDTH)
        self._batches: dict = {}
        self.released = False

    def _image(self, img: np.ndarray, srgb: bool) -> moderngl.Texture:
        """A mipmapped, anisotropically filtered RGBA8 texture of ``img`` (H, W, 3 or 4)."""
        if img.shape[2] == 3:
            img = np.concatenate([img, np.full(img.shape[:2] + (1,), 255, np.uint8)], axis=2)
        extra = {"internal_format": _GL_SRGB8_ALPHA8} if srgb else {}
        tex = self.scope.track(self.scope.ctx.texture((img.shape[1], img.shape[0]), 4,
                                                      np.ascontiguousarray(img), **extra))
        tex.build_mipmaps()
        tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        # Anisotropic filtering: surfaces seen at a slant (a body's flanks) keep their
        # detail instead of taking the blurrier mip level of their steepest axis.
        tex.anisotropy = self.renderer.anisotropy
        return tex

    def _upload_level(self, m: SkinnedMesh) -> _Level:
        v = m.vertex_count
        geo = np.empty((v, 6), np.float32)
        geo[:, :3], geo[:, 3:] = m.vertices, m.vertex_normals
        attr = np.zeros(v, dtype=[("uv", "f4", 2), ("color", "u1", 4), ("joints", "u2", 4),
                                  ("weights", "f4", 4)])
        attr["uv"] = m.uv if m.uv is not None else 0.0
        attr["color"] = m.colors if m.colors is not None else 255
        attr["joints"], attr["weights"] = m.joints, m.weights
        s = self.scope
        k = m.max_influences
        tangents = None
        if m.maps.normal is not None and m.uv is not None:   # each level's own, from its UVs
            tangents = s.buffer(vertex_tangents(m.vertices, m.vertex_normals, m.uv, m.faces).tobytes())
        return _Level(s.buffer(geo.tobytes()), s.buffer(attr.tobytes()),
                      s.buffer(np.ascontiguousarray(m.faces, np.uint32).tobytes()), v, 3 * m.face_count,
                      1 if k <= 1 else 2 if k == 2 else 4, tangents)

    @property
    def level_count(self) -> int:
        return len(self.levels)

    def set_vertices(self, level: int, positions, normals) -> None:
        """Replace a level's positions and normals (V, 3) (CPU-skinned meshes)."""
        lv = self.levels[level]
        geo = np.empty((lv.vertex_count, 6), np.float32)
        geo[:, :3], geo[:, 3:] = positions, normals
        lv.geometry.write(geo.tobytes())

    @property
    def bone_texture(self) -> moderngl.Texture | None:
        """The texture the CPU-computed bone matrices of all instances go into (None
        until the first draw with bones)."""
        return self._bones.texture

    def upload_bones(self, bones: np.ndarray) -> moderngl.Texture:
        """Write (N, J, 4, 4) bone matrices into the bone texture (one upload)."""
        return self._bones.write(matrix_texels(bones),
                                 f"{len(bones)} instances x {self.joint_count} joints")

    def batch(self, level: int, baked: bool) -> _Batch:
        key = (level, baked)
        b = self._batches.get(key)
        if b is None:
            r = self.renderer
            lv = self.levels[level]
            prog = r._skin_program(baked, lv.influences, self.normal_mapped, self.glows)
            b = _Batch(self.scope, lv, prog, r._prog_shadow, r._quad)
            self._batches[key] = b
        return b

    def release(self) -> None:
        """Free this mesh's GPU objects now (the renderer frees the rest at its release)."""
        if not self.released:
            self.renderer.gl.make_current()
            self.scope.release()
            self.released = True
            if self in self.renderer._meshes:
                self.renderer._meshes.remove(self)


class GpuBake:
    """A :class:`runtime.baked.BakedAnimation` uploaded into one float texture
    (layout: :meth:`runtime.baked.BakedAnimation.texels`)."""

    def __init__(self, renderer: Renderer, baked: BakedAnimation):
        self.baked = baked
        texels = baked.texels()
        rows = -(-len(texels) // MATRIX_TEXTURE_WIDTH)
        if rows > _MAX_TEXTURE_ROWS:
            raise RenderError(f"baked animation of {baked.total_frames} frames x {baked.joint_count} "
                              f"joints needs {rows} texture rows, more than {_MAX_TEXTURE_ROWS}")
        self.centers_offset = 2 * baked.total_frames * baked.joint_count
        self.scope = ResourceScope(renderer.ctx)
        self.texture = _FloatRows(self.scope, MATRIX_TEXTURE_WIDTH).write(texels, "baked animation")

    def release(self) -> None:
        self.scope.release()


# -- text --------------------------------------------------------------------------------


class _Font:
    """ASCII 32..126 rasterised from Pillow's default font into one R8 atlas."""

    def __init__(self, scope: ResourceScope, size: int):
        from PIL import Image, ImageDraw, ImageFont

        try:
            font = ImageFont.load_default(size=size)
        except TypeError:                       # Pillow without FreeType sizes
            font = ImageFont.load_default()
        chars = [chr(c) for c in range(32, 127)]
        if hasattr(font, "getmetrics"):
            ascent, descent = font.getmetrics()
        else:
            ascent, descent = 11, 0
        self.height = ascent + descent
        self.advance = np.array([font.getlength(ch) for ch in chars], np.float32)
        cell = int(math.ceil(max(self.advance.max(), 1))) + 2
        cols = 16
        rows = -(-len(chars) // cols)
        img = Image.new("L", (cols * cell, rows * self.height), 0)
        draw = ImageDraw.Draw(img)
        for i, ch in enumerate(chars):
            draw.text(((i % cols) * cell, (i // cols) * self.height), ch, fill=255, font=font)
        self.cell, self.cols = cell, cols
        self.atlas_size = img.size
        self.texture = scope.texture(img.size, 1, img.tobytes())
        self.texture.filter = (moderngl.NEAREST, moderngl.NEAREST)

    def layout(self, text: str, x: float, y: float, scale: float = 1.0) -> np.ndarray:
        """(6 * len(text), 4) float32 vertices (pixel x, y, u, v) of a line of text."""
        codes = np.frombuffer(text.encode("ascii", "replace"), np.uint8).astype(np.int64) - 32
        codes = np.clip(codes, 0, len(self.advance) - 1)
        adv = self.advance[codes] * scale
        x0 = x + np.concatenate([[0.0], np.cumsum(adv)[:-1]])
        w, h = self.cell * scale, self.height * scale
        aw, ah = self.atlas_size
        u0 = (codes % self.cols) * self.cell / aw
        v0 = (codes // self.cols) * self.height / ah
        u1, v1 = u0 + self.cell / aw, v0 + self.height / ah
        corners = [(0, 0), (1, 0), (0, 1), (1, 0), (1, 1), (0, 1)]
        out = np.empty((len(codes), 6, 4), np.float32)
        for k, (cx, cy) in enumerate(corners):
            out[:, k, 0] = x0 + cx * w
            out[:, k, 1] = y + cy * h
            out[:, k, 2] = u1 if cx else u0
            out[:, k, 3] = v1 if cy else v0
        return out.reshape(-1, 4)


# -- the renderer ---------------------------------------------------------------------------


class Renderer:
    """Draws skinned crowds into a :class:`runtime.gl.GLContext`'s framebuffer."""

    def __init__(self, gl: GLContext, settings: RenderSettings = RenderSettings()):
        if gl.ctx is None:
            raise RenderError("Renderer: the GLContext was already released")
        self.gl = gl
        self.ctx = gl.ctx
        self.settings = settings
        #: The textures' anisotropic filtering (:func:`texture_anisotropy`).
        self.anisotropy = texture_anisotropy(self.ctx, settings)
        self.scope = ResourceScope(self.ctx)
        self.released = False
        self._meshes: list[GpuMesh] = []
        self._bakes: dict[str, GpuBake] = {}
        try:
            self._create()
        except BaseException:
            self.release()
            raise

    def _create(self) -> None:
        self.gl.make_current()
        settings = self.settings
        s = self.scope
        self._skin_programs: dict = {}
        self._prog_ground = s.program("ground.vert.glsl", "ground.frag.glsl")
        self._prog_shadow = s.program("shadow.vert.glsl", "shadow.frag.glsl")
        self._prog_text = s.program("text.vert.glsl", "text.frag.glsl")
        self._prog_palette = s.program("palette.vert.glsl", "palette.frag.glsl")
        self._palette_vao = s.vertex_array(self._prog_palette, [])
        self._white = s.texture((1, 1), 4, bytes([255, 255, 255, 255]))
        self._quad = s.buffer(np.array([-1, -1, 1, -1, -1, 1, 1, 1], np.float32).tobytes())
        e = float(settings.ground_extent)
        ground = np.array([-e, -e, e, -e, -e, e, e, e], np.float32)
        self._ground_vao = s.vertex_array(self._prog_ground, [(s.buffer(ground.tobytes()), "2f", "a_xz")])
        self._font = _Font(s, settings.text_size)
        self._text_capacity = 0
        self._text_buffer = self._text_vao = None
        self._text_lines: list = []
        self.camera: Camera | None = None
        self.stats = FrameStats()
        self._setup_lighting()
        check_error(self.ctx, "creating the renderer")

    def _skin_program(self, baked: bool, influences: int, normal_mapped: bool = False,
                      glows: bool = False) -> moderngl.Program:
        """The skinning shader variant (dynamic or baked, 1/2/4 influences, with a normal
        map, glowing; blending by ``settings.skinning``), compiled once."""
        key = (bool(baked), int(influences), bool(normal_mapped), bool(glows))
        prog = self._skin_programs.get(key)
        if prog is None:
            defines = {"INFLUENCES": key[1]}
            for name, on in (("BAKED", baked), ("NORMAL_MAP", normal_mapped), ("EMISSIVE", glows),
                             ("DUAL_QUATERNION", self.settings.skinning == "dual_quaternion")):
                if on:
                    defines[name] = 1
            prog = self.scope.program("skinned.vert.glsl", "lit.frag.glsl", defines)
            self._light(prog)
            _set(prog, "u_matrices", 0)
            _set(prog, "u_base_texture", 1)
            _set(prog, "u_normal_map", 5)
            _set(prog, "u_emissive_map", 6)
            _set(prog, "u_baked", 3)
            if self.camera is not None:
                _set(prog, "u_view_proj", self.camera.view_proj.astype(np.float32))
                _set(prog, "u_eye", tuple(float(x) for x in self.camera.eye))
            self._skin_programs[key] = prog
        return prog

    def _light(self, prog) -> None:
        st = self.settings
        sun = np.asarray(st.sun_direction, np.float64)
        _set(prog, "u_sun_dir", tuple(sun / np.linalg.norm(sun)))
        _set(prog, "u_sun_color", tuple(st.sun_color))
        _set(prog, "u_sky_color", tuple(st.sky_light))
        _set(prog, "u_ground_color", tuple(st.ground_light))
        _set(prog, "u_fog_color", tuple(srgb_to_linear(st.sky_color)))
        _set(prog, "u_fog_density", float(st.fog_density))

    def _setup_lighting(self) -> None:
        st = self.settings
        self._light(self._prog_ground)
        for key in ((False, 4), (True, 4)):           # compile the common variants up front
            self._skin_program(*key)
        _set(self._prog_ground, "u_ground_albedo_a", tuple(st.ground_albedo[0]))
        _set(self._prog_ground, "u_ground_albedo_b", tuple(st.ground_albedo[1]))
        _set(self._prog_shadow, "u_shadow_strength", float(st.shadow_strength))
        _set(self._prog_text, "u_font", 2)
        _set(self._prog_palette, "u_baked", 3)
        _set(self._prog_palette, "u_anim", 4)
        _set(self._prog_palette, "u_width", MATRIX_TEXTURE_WIDTH)

    # -- resources ---------------------------------------------------------------------

    def add_mesh(self, levels, switch_pixels=None) -> GpuMesh:
        """Upload a SkinnedMesh, or its levels of detail (a :class:`runtime.lod.Lods` from
        :func:`runtime.lod.build_lods`, or a list, level 0 first), switched at
        ``switch_pixels`` (default: the Lods' own, or derived from geometric errors)."""
        self.gl.make_current()
        m = GpuMesh(self, levels, switch_pixels)
        self._meshes.append(m)
        check_error(self.ctx, "uploading a mesh")
        return m

    def add_baked(self, baked: BakedAnimation) -> GpuBake:
        """Upload a baked clip set once (the same contents share one texture)."""
        b = self._bakes.get(baked.key)
        if b is None:
            self.gl.make_current()
            b = self._bakes[baked.key] = GpuBake(self, baked)
            check_error(self.ctx, "uploading a baked animation")
        return b

    # -- frame ---------------------------------------------------------------------------

    def begin_frame(self, camera: Camera) -> None:
        """Clear, set the camera, draw the ground."""
        if tuple(camera.size) != tuple(self.gl.size):
            camera = camera.with_size(self.gl.size)
        self.gl.make_current()
        self.camera = camera
        self.stats = FrameStats()
        self._text_lines.clear()
        ctx = self.ctx
        self.gl.framebuffer.use()
        self.gl.framebuffer.clear(*self.settings.sky_color, 1.0, depth=1.0)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.BLEND)
        if self.settings.cull_back_faces:
            ctx.enable(moderngl.CULL_FACE)
        else:
            ctx.disable(moderngl.CULL_FACE)
        vp = camera.view_proj.astype(np.float32)
        eye = tuple(float(x) for x in camera.eye)
        for prog in (*self._skin_programs.values(), self._prog_ground, self._prog_shadow):
            _set(prog, "u_view_proj", vp)
            _set(prog, "u_eye", eye)
        if self.settings.ground:
            ctx.disable(moderngl.CULL_FACE)
            self._ground_vao.render(moderngl.TRIANGLE_STRIP)
            if self.settings.cull_back_faces:
                ctx.enable(moderngl.CULL_FACE)
            self.stats.draw_calls += 1

    def instance_levels(self, mesh: GpuMesh, model: np.ndarray, cull: bool = True) -> np.ndarray:
        """(N,) level of detail of each instance (-1: outside the view) for the current
        camera: projected size of the mesh's bounding sphere under each model matrix."""
        if self.camera is None:
            raise RenderError("instance_levels: call begin_frame(camera) first")
        model = np.asarray(model, np.float32)
        centers = np.einsum("nij,j->ni", model[:, :3, :3], mesh.center.astype(np.float32)) + model[:, :3, 3]
        radii = mesh.radius * np.linalg.norm(model[:, :3, 0], axis=1)
        levels = _lod.select_levels(self.camera, centers, radii, mesh.switch_pixels, cull=cull)
        return np.minimum(levels, mesh.level_count - 1)

    def draw(self, mesh: GpuMesh, model, *, bones=None, baked: GpuBake | None = None, clip=None,
             time=None, tint=None, levels=None) -> int:
        """Draw N instances of ``mesh``; returns how many were drawn (not culled).

        model: (N, 4, 4) model matrices (see :func:`runtime.skinning.instance_matrices`).
        bones: (N, J, 4, 4) bone matrices (``G @ inverse_bind``), or
        baked + clip (N,) (indices or names) + time (N,) seconds: play baked animation.
        tint: (N, 4) or (4,) linear RGBA multipliers. levels: (N,) level per instance
            (-1 skips it); None chooses by screen size and culls (:meth:`instance_levels`).
        """
        if self.camera is None:
            raise RenderError("draw: call begin_frame(camera) first")
        if mesh.released or mesh.renderer is not self:
            raise RenderError("draw: the mesh was released or belongs to another renderer")
        model = np.asarray(model, np.float32)
        if model.ndim != 3 or model.shape[1:] != (4, 4):
            raise RenderError(f"draw: model must be (N, 4, 4) matrices, got {model.shape}")
        n = len(model)
        if n == 0:
            return 0
        records = np.empty((n, INSTANCE_FLOATS), np.float32)
        records[:, :16] = model.transpose(0, 2, 1).reshape(n, 16)
        records[:, 16:20] = 1.0 if tint is None else np.broadcast_to(np.asarray(tint, np.float32), (n, 4))
        if (bones is None) == (baked is None):
            raise RenderError("draw: give either bones or baked (+ clip and time)")
        if bones is not None:
            bones = np.asarray(bones, np.float32)
            if bones.shape != (n, mesh.joint_count, 4, 4):
                raise RenderError(f"draw: bones must be ({n}, {mesh.joint_count}, 4, 4), got {bones.shape}")
            matrices = mesh.upload_bones(bones)
            records[:, 20] = np.arange(n, dtype=np.float32)
            records[:, 21:24] = 0.0
            in_vertex_shader = False
        else:
            if baked.baked.joint_count != mesh.joint_count:
                raise RenderError(f"draw: baked animation has {baked.baked.joint_count} joints, the "
                                  f"mesh {mesh.joint_count}")
            if clip is None or time is None:
                raise RenderError("draw: baked animation needs clip and time per instance")
            anim = baked.baked.instance_anim(np.broadcast_to(np.asarray(clip), (n,)),
                                             np.broadcast_to(np.asarray(time, np.float64), (n,)))
            baked.texture.use(3)
            in_vertex_shader = not self.settings.baked_palette
            if in_vertex_shader:
                records[:, 20:24] = anim
                matrices = baked.texture
            else:
                matrices = self._resolve_palette(mesh, baked, anim)
                records[:, 20] = np.arange(n, dtype=np.float32)
                records[:, 21:24] = 0.0
        if levels is None:
            levels = self.instance_levels(mesh, model)
        else:
            levels = np.asarray(levels, np.int64)
            if levels.shape != (n,) or levels.max(initial=-1) >= mesh.level_count or \
                    levels.min(initial=0) < -1:
                raise RenderError(f"draw: levels must be ({n},) in -1..{mesh.level_count - 1}")
        # Partition instances by level with one stable sort.
        order = np.argsort(levels, kind="stable")
        counts = np.bincount(levels + 1, minlength=mesh.level_count + 1)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        self.stats.culled += int(counts[0])
        matrices.use(0)
        mesh.texture.use(1)
        if mesh.normal_mapped:
            mesh.normal_map.use(5)
        if mesh.glows:
            mesh.emissive_map.use(6)
        _set(self._prog_shadow, "u_shadow_center", tuple(mesh.shadow_center.tolist()))
        _set(self._prog_shadow, "u_shadow_radius", tuple(mesh.shadow_radius.tolist()))
        drawn = 0
        for level in range(mesh.level_count):
            lo, hi = bounds[level + 1], bounds[level + 2]
            k = int(hi - lo)
            if k == 0:
                continue
            batch = mesh.batch(level, in_vertex_shader)
            batch.write(records[order[lo:hi]])
            prog = batch.skin_prog
            _set(prog, "u_joint_count", int(mesh.joint_count))
            _set(prog, "u_base_color", mesh.base_color)      # glTF baseColorFactor: linear
            _set(prog, "u_textured", bool(mesh.textured))
            _set(prog, "u_alpha_cutoff", mesh.alpha_cutoff)
            if mesh.normal_mapped:
                _set(prog, "u_normal_scale", mesh.normal_scale)
            if mesh.glows:
                _set(prog, "u_emissive", mesh.emissive)          # glTF emissiveFactor: linear
            if in_vertex_shader:
                _set(prog, "u_centers", int(baked.centers_offset))
            if self.settings.shadows:
                self._draw_shadows(batch, k)
            both_sides = mesh.double_sided and self.settings.cull_back_faces
            if both_sides:                          # glTF doubleSided: no culling for this mesh
                self.ctx.disable(moderngl.CULL_FACE)
            batch.skin_vao.render(moderngl.TRIANGLES, instances=k)
            if both_sides:
                self.ctx.enable(moderngl.CULL_FACE)
            lv = mesh.levels[level]
            st = self.stats
            st.draw_calls += 1
            st.instances += k
            st.vertices += k * lv.vertex_count
            st.triangles += k * lv.index_count // 3
            st.add_level(level, k)
            drawn += k
        return drawn

    def _resolve_palette(self, mesh: GpuMesh, baked: GpuBake, anim: np.ndarray) -> moderngl.Texture:
        """Evaluate baked animation for N instances into the mesh's bone palette (one
        fragment per palette texel) and return the palette texture."""
        n, j = len(anim), mesh.joint_count
        mesh._anim.write(anim, f"{n} baked instances").use(4)
        texels = n * j * TEXELS_PER_MATRIX
        palette = mesh._palette.ensure(texels, f"{n} baked instances x {j} joints")
        rows = -(-texels // MATRIX_TEXTURE_WIDTH)
        p = self._prog_palette
        _set(p, "u_joint_count", j)
        _set(p, "u_matrix_count", n * j)
        _set(p, "u_centers", int(baked.centers_offset))
        ctx = self.ctx
        ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE | moderngl.BLEND)
        fbo = mesh._palette.fbo
        fbo.viewport = (0, 0, MATRIX_TEXTURE_WIDTH, rows)
        fbo.use()
        self._palette_vao.render(moderngl.TRIANGLES, vertices=3)
        self.gl.framebuffer.use()
        ctx.enable(moderngl.DEPTH_TEST)
        if self.settings.cull_back_faces:
            ctx.enable(moderngl.CULL_FACE)
        self.stats.draw_calls += 1
        return palette

    def _draw_shadows(self, batch: _Batch, k: int) -> None:
        ctx, fb = self.ctx, self.gl.framebuffer
        ctx.enable(moderngl.BLEND)
        ctx.blend_func = moderngl.DST_COLOR, moderngl.ZERO
        ctx.disable(moderngl.CULL_FACE)
        fb.depth_mask = False
        ctx.polygon_offset = -1.0, -2.0
        batch.shadow_vao.render(moderngl.TRIANGLE_STRIP, instances=k)
        ctx.polygon_offset = 0.0, 0.0
        fb.depth_mask = True
        ctx.disable(moderngl.BLEND)
        if self.settings.cull_back_faces:
            ctx.enable(moderngl.CULL_FACE)
        self.stats.draw_calls += 1

    def text(self, line: str, x: float = 8.0, y: float = 6.0, scale: float = 1.0) -> None:
        """Queue a line of ASCII text at pixel (x, y) from the top-left (drawn by end_frame)."""
        self._text_lines.append((str(line), float(x), float(y), float(scale)))

    def _draw_text(self) -> None:
        if not self._text_lines:
            return
        verts = np.concatenate([self._font.layout(*t) for t in self._text_lines])
        n = len(verts)
        if n > self._text_capacity:
            if self._text_vao is not None:
                self.scope.forget(self._text_vao)
                self.scope.forget(self._text_buffer)
            self._text_capacity = max(1024, 1 << int(math.ceil(math.log2(n))))
            self._text_buffer = self.scope.buffer(reserve=self._text_capacity * 16, dynamic=True)
            self._text_vao = self.scope.vertex_array(
                self._prog_text, [(self._text_buffer, "2f 2f", "a_pos", "a_uv")])
        self._text_buffer.write(verts.tobytes())
        ctx = self.ctx
        ctx.disable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        ctx.enable(moderngl.BLEND)
        ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA
        self._font.texture.use(2)
        p = self._prog_text
        _set(p, "u_screen", tuple(float(s) for s in self.gl.size))
        for offset, color in (((1.0, 1.0), (0.0, 0.0, 0.0, 0.8)), ((0.0, 0.0), self.settings.text_color)):
            _set(p, "u_offset", offset)
            _set(p, "u_color", tuple(color))
            self._text_vao.render(moderngl.TRIANGLES, vertices=n)
            self.stats.draw_calls += 1
        ctx.disable(moderngl.BLEND)
        ctx.enable(moderngl.DEPTH_TEST)

    def end_frame(self) -> None:
        """Draw the queued text, check for GL errors, present (windows)."""
        self._draw_text()
        check_error(self.ctx, "rendering the frame")
        self.gl.present()

    # -- readback ----------------------------------------------------------------------------

    def read_color(self) -> np.ndarray:
        """(H, W, 3) uint8 sRGB of the last frame, row 0 at the top."""
        return self.gl.read_color()

    def read_depth(self) -> np.ndarray:
        """(H, W) float32 view depth in metres, 0 where nothing was drawn."""
        cam = self.camera or Camera(size=self.gl.size)
        return cam.linear_depth(self.gl.read_depth())

    # -- lifetime ----------------------------------------------------------------------------

    @property
    def live_objects(self) -> int:
        """GPU objects this renderer holds now (0 after :meth:`release`)."""
        return self.scope.live + sum(m.scope.live for m in self._meshes) + \
            sum(b.scope.live for b in self._bakes.values())

    def release(self) -> None:
        """Release every GPU object the renderer created (meshes, bakes, programs...)."""
        if self.released:
            return
        scopes = [m.scope for m in self._meshes] + [b.scope for b in self._bakes.values()] + [self.scope]
        if self.gl.ctx is None:              # the context went first and took everything with it
            for sc in scopes:
                sc.abandon()
        else:
            self.gl.make_current()
            for sc in scopes:
                sc.release()
        for m in self._meshes:
            m.released = True
        self._meshes.clear()
        self._bakes.clear()
        self.released = True

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class FrameTimer:
    """Frames per second over a sliding window of recent frames."""

    def __init__(self, window: int = 30):
        self._times: list[float] = []
        self.window = window

    def tick(self) -> float:
        now = _time.perf_counter()
        self._times.append(now)
        if len(self._times) > self.window:
            self._times.pop(0)
        if len(self._times) < 2:
            return 0.0
        return (len(self._times) - 1) / (self._times[-1] - self._times[0])
