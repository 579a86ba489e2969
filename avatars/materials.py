"""One look from several: the parts of a character drawn with different materials,
made into one mesh's colours and one base-colour texture.

A :class:`~avatars.mesh.SkinnedMesh` has one material (a base-colour texture, a
factor, vertex colours), as the runtime draws a character in one call. Characters made
in DCC tools come in several primitives or meshes with materials of their own (skin,
clothes, hair, eyes). :func:`combine_looks` keeps what each part shows:

- when no part has a texture, each part's base-colour factor is multiplied into its
  vertex colours (white where it had none), in linear light as glTF multiplies;
- otherwise every part's texture, multiplied by its factor, and a small solid block for
  each part without one, are packed into one atlas (rows of images, tallest first,
  each surrounded by ``padding`` texels copied from its border so that bilinear
  filtering at its edges reads its own colours), and each part's texture coordinates
  are moved into its image's place. Texture coordinates outside [0, 1] (a tiling
  texture) are wrapped per vertex, which is exact only for triangles that do not cross
  a tile's border: :func:`combine_looks` counts such vertices so that the caller can
  say so;
- cut-outs (glTF ``MASK``: hair cards, eyelashes) keep their alpha and cutoff, the
  opaque parts get alpha 1 (glTF ignores theirs); blended parts become cut-outs at 0.5
  (:func:`mask_cutoff`);
- the other maps (normal, metallic-roughness, occlusion, emissive:
  :class:`~avatars.mesh.MaterialMaps`) go into atlases of their own laid out as the
  base colour's, so that the one set of texture coordinates reads them all: each
  part's images are brought to one size (the largest of them), its factors are baked
  into its texels (the normal map's scale, metallic and roughness, the occlusion's
  strength, the emissive colour), and a part without a map gets a solid block of
  what the map would say there (a flat normal, its factors, no occlusion, its emissive
  colour). A map is made only when a part has one, or (metallic-roughness, emissive)
  when the parts' factors differ.

Written here: trimesh's ``material.pack`` packs too, but it multiplies base-colour
factors into the sRGB values (a factor of 0.5 on full green gives 128 where a glTF
viewer shows 188) and wraps every coordinate without saying so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh import MaterialMaps
from .srgb import linear_to_srgb, srgb_to_linear


@dataclass(frozen=True, eq=False)
class Look:
    """One part's material: ``texture`` (H, W, 3 or 4) uint8 sRGB or None, the
    base-colour ``factor`` (4,) linear RGBA, glTF's ``alpha_mode`` ("OPAQUE": alpha
    ignored, "MASK": cut out below ``alpha_cutoff``, "BLEND": blended), and whether the
    back of its triangles is drawn (``double_sided``: the mesh of several looks is
    double-sided if any of them is, as drawing a back face loses nothing), and its
    other ``maps`` (:class:`~avatars.mesh.MaterialMaps`), read through the same texture
    coordinates as ``texture``."""

    texture: np.ndarray | None
    factor: tuple = (1.0, 1.0, 1.0, 1.0)
    alpha_mode: str = "OPAQUE"
    alpha_cutoff: float = 0.5
    double_sided: bool = False
    maps: MaterialMaps = MaterialMaps()


def mask_cutoff(looks: list[Look]) -> tuple[float | None, bool]:
    """The one alpha cutoff a mesh of these looks is drawn with (None: opaque) and
    whether it stands in for something else: blended transparency drawn as a cutout at
    0.5 (the runtime sorts no transparent triangles), or masks with different cutoffs
    (0.5 for all)."""
    cut = {lk.alpha_cutoff if lk.alpha_mode == "MASK" else 0.5 for lk in looks if lk.alpha_mode != "OPAQUE"}
    if not cut:
        return None, False
    blended = any(lk.alpha_mode == "BLEND" for lk in looks)
    return (cut.pop(), blended) if len(cut) == 1 else (0.5, True)


@dataclass(frozen=True, eq=False)
class Combined:
    """What :func:`combine_looks` made: texture coordinates (V, 2) or None, vertex
    colours (V, 4) uint8 sRGB or None, the texture (H, W, C) uint8 or None, the base
    colour factor that goes with them, the alpha cutoff (:func:`mask_cutoff`; the
    opaque parts' alpha is set to 1, as glTF ignores it), whether that cutoff stands in
    for blending or other cutoffs (``approximated``), ``wrapped``: vertices whose
    texture coordinates lay outside [0, 1] and were wrapped, and ``double_sided``."""

    uv: np.ndarray | None
    colors: np.ndarray | None
    texture: np.ndarray | None
    base_color: tuple
    wrapped: int
    alpha_cutoff: float | None = None
    approximated: bool = False
    double_sided: bool = False
    maps: MaterialMaps = MaterialMaps()


#: Side of the solid block an untextured part gets in a combined atlas (texels).
SOLID = 4


def _times_factor(image: np.ndarray, factor) -> np.ndarray:
    """(H, W, 4) uint8 sRGB: ``image`` (sRGB, 3 or 4 channels) times ``factor`` (linear
    RGBA), as a glTF viewer multiplies them."""
    rgba = np.ones(image.shape[:2] + (4,), np.float64)
    rgba[..., :3] = srgb_to_linear(image[..., :3] / 255.0)
    if image.shape[2] == 4:
        rgba[..., 3] = image[..., 3] / 255.0
    rgba *= np.asarray(factor, np.float64)
    rgba[..., :3] = linear_to_srgb(np.clip(rgba[..., :3], 0.0, 1.0))
    return np.round(np.clip(rgba, 0.0, 1.0) * 255).astype(np.uint8)


def pack_images(images: list[np.ndarray], padding: int = 4, background=(0, 0, 0, 0)):
    """Pack (H_k, W_k, 4) images into one atlas, in rows, tallest first, each grown by
    ``padding`` texels copied from its border, on ``background`` (RGBA). Returns the
    atlas (H, W, 4) uint8, sides powers of two, and the (K, 2) column and row of each
    image's first texel. Images of the same sizes are always packed to the same places."""
    p = int(padding)
    sizes = np.array([(im.shape[0] + 2 * p, im.shape[1] + 2 * p) for im in images])
    width = 1 << int(np.ceil(np.log2(max(sizes[:, 1].max(), np.sqrt((sizes[:, 0] * sizes[:, 1]).sum())))))
    places = np.zeros((len(images), 2), np.int64)
    x = y = row = 0
    for k in np.argsort(-sizes[:, 0], kind="stable"):
        h, w = sizes[k]
        if x + w > width:
            x, y, row = 0, y + row, 0
        places[k] = (x, y)
        x, row = x + w, max(row, h)
    height = 1 << int(np.ceil(np.log2(y + row)))
    atlas = np.empty((height, width, 4), np.uint8)
    atlas[...] = np.asarray(background, np.uint8)
    for k, im in enumerate(images):
        x, y = places[k]
        h, w = sizes[k]
        atlas[y:y + h, x:x + w] = np.pad(im, ((p, p), (p, p), (0, 0)), mode="edge")
    return atlas, places + p


#: The maps' texel where a part has no map, before its factors: a flat normal, full
#: metalness and roughness and full emission (so that the factors say all), no occlusion.
_NEUTRAL = {"normal": (128, 128, 255), "metallic_roughness": (255, 255, 255),
            "occlusion": (255, 255, 255), "emissive": (255, 255, 255)}


def _map_kinds(looks: list[Look], uv) -> list[str]:
    """The maps the combined look needs: those a part has an image for, and
    metallic-roughness or emissive where the parts' factors differ."""
    kinds = []
    for kind in MaterialMaps.IMAGES:
        if uv is not None and any(getattr(lk.maps, kind) is not None for lk in looks):
            kinds.append(kind)
        elif kind == "metallic_roughness" and len({(lk.maps.metallic, lk.maps.roughness)
                                                   for lk in looks}) > 1:
            kinds.append(kind)
        elif kind == "emissive" and len({lk.maps.emissive_factor for lk in looks}) > 1:
            kinds.append(kind)
    return kinds


def _baked(kind: str, image: np.ndarray, maps: MaterialMaps) -> np.ndarray:
    """(H, W, 4) uint8: one part's map ``image`` (3 or 4 channels) with that part's
    factors baked in, as a glTF viewer applies them (alpha 255)."""
    unit = {"normal": maps.normal_scale == 1.0, "occlusion": maps.occlusion_strength == 1.0}
    if unit.get(kind, False):
        out = np.full(image.shape[:2] + (4,), 255, np.uint8)
        out[..., :3] = image[..., :3]     # nothing to bake: the texels as they are
        return out
    rgb = image[..., :3].astype(np.float64) / 255.0
    if kind == "normal":                  # glTF: normalize((2 t - 1) * (scale, scale, 1))
        n = rgb * 2.0 - 1.0
        n[..., :2] *= maps.normal_scale
        length = np.linalg.norm(n, axis=-1, keepdims=True)
        n = np.where(length > 1e-6, n / np.maximum(length, 1e-6), (0.0, 0.0, 1.0))
        rgb = (n + 1.0) / 2.0
    elif kind == "metallic_roughness":    # green roughness, blue metalness (linear)
        rgb[..., 1] *= maps.roughness
        rgb[..., 2] *= maps.metallic
    elif kind == "occlusion":             # glTF: 1 + strength * (texel - 1), red channel
        rgb[..., 0] = 1.0 + maps.occlusion_strength * (rgb[..., 0] - 1.0)
    else:                                 # emissive: sRGB texel times the linear factor
        rgb = linear_to_srgb(np.clip(srgb_to_linear(rgb) * np.asarray(maps.emissive_factor), 0.0, 1.0))
    out = np.full(image.shape[:2] + (4,), 255, np.uint8)
    out[..., :3] = np.round(np.clip(rgb, 0.0, 1.0) * 255)
    return out


def _resized(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` resampled (Lanczos) to ``size`` (H, W), or itself at that size."""
    if image.shape[:2] == tuple(size):
        return image
    from PIL import Image

    return np.asarray(Image.fromarray(image).resize((int(size[1]), int(size[0])), Image.Resampling.LANCZOS))


def _cell_images(look: Look, size, kinds: list[str], imaged: bool) -> dict[str, np.ndarray]:
    """One part's (H, W, 4) images for the atlases: the base colour times its factor and
    each map in ``kinds`` with its factors baked in, all ``size`` (H, W), solid blocks
    of what they say where the part has no image."""
    def solid(texel):
        return np.broadcast_to(np.asarray(texel, np.uint8), tuple(size) + (len(texel),)).copy()

    def own(image, neutral):
        return _resized(image, size) if imaged and image is not None else solid(neutral)

    out = {"base": _times_factor(own(look.texture, (255, 255, 255, 255)), look.factor)}
    for kind in kinds:
        out[kind] = _baked(kind, own(getattr(look.maps, kind), _NEUTRAL[kind]), look.maps)
    return out


def _shared_maps(looks: list[Look]) -> MaterialMaps:
    """The factors all ``looks`` share (:func:`_map_kinds` found no map to make)."""
    first = looks[0].maps
    return MaterialMaps(metallic=first.metallic, roughness=first.roughness,
                        emissive_factor=first.emissive_factor)


def combine_looks(looks: list[Look], vertex_look: np.ndarray, uv: np.ndarray | None,
                  colors: np.ndarray | None, *, padding: int = 4, max_size: int = 8192) -> Combined:
    """One mesh's appearance from the ``looks`` of its parts (module doc); one look is
    kept as it is (its texture and maps need ``uv``).

    vertex_look: (V,) index into ``looks`` of each vertex's part; uv: (V, 2) glTF
    texture coordinates (origin top-left) or None; colors: (V, 4) uint8 sRGB or None.
    An atlas wider or taller than ``max_size`` is packed again from images halved in
    size until it fits."""
    vertex_look = np.asarray(vertex_look, np.int64)
    n = len(vertex_look)
    cutoff, approximated = mask_cutoff(looks)
    sides = any(lk.double_sided for lk in looks)
    if len(looks) == 1:
        lk = looks[0]
        texture = lk.texture if uv is not None else None
        maps = lk.maps if uv is not None else lk.maps.without_images()
        return Combined(uv, colors, texture, tuple(lk.factor), 0, cutoff, approximated, sides, maps)
    opaque_look = np.array([lk.alpha_mode == "OPAQUE" for lk in looks])
    if cutoff is not None and colors is not None:
        colors = colors.copy()
        colors[opaque_look[vertex_look], 3] = 255
    kinds = _map_kinds(looks, uv)
    imaged = [uv is not None and (lk.texture is not None or bool(lk.maps.images)) for lk in looks]
    if not any(imaged) and not kinds:
        rgba = np.ones((n, 4))
        if colors is not None:
            rgba[:, :3] = srgb_to_linear(colors[:, :3] / 255.0)
            rgba[:, 3] = colors[:, 3] / 255.0
        rgba *= np.array([lk.factor for lk in looks], np.float64)[vertex_look]
        rgba[opaque_look[vertex_look], 3] = 1.0
        rgba[:, :3] = linear_to_srgb(np.clip(rgba[:, :3], 0.0, 1.0))
        out = np.round(np.clip(rgba, 0.0, 1.0) * 255).astype(np.uint8)
        return Combined(uv, out, None, (1.0, 1.0, 1.0, 1.0), 0, cutoff, approximated, sides,
                        _shared_maps(looks))
    sizes = []
    for lk, im in zip(looks, imaged):
        shapes = [a.shape[:2] for a in [lk.texture, *lk.maps.images.values()] if a is not None] if im else []
        sizes.append(tuple(np.max(shapes, axis=0)) if shapes else (SOLID, SOLID))
    cells = [_cell_images(lk, size, kinds, im) for lk, size, im in zip(looks, sizes, imaged)]
    for cell, lk in zip(cells, looks):
        if lk.alpha_mode == "OPAQUE":
            cell["base"][..., 3] = 255
    background = {"base": (0, 0, 0, 0), **{kind: _NEUTRAL[kind] + (255,) for kind in kinds}}
    while True:
        atlases = {kind: pack_images([cell[kind] for cell in cells], padding, background[kind])
                   for kind in ("base", *kinds)}
        atlas, places = atlases["base"]
        if max(atlas.shape[:2]) <= max_size:
            break
        cells = [cell if not im else {kind: _resized(a, (max(1, a.shape[0] // 2), max(1, a.shape[1] // 2)))
                                      for kind, a in cell.items()}
                 for cell, im in zip(cells, imaged)]
    height, width = atlas.shape[:2]
    new_uv = np.zeros((n, 2), np.float32)
    wrapped = 0
    for k, (cell, im) in enumerate(zip(cells, imaged)):
        sel = vertex_look == k
        h, w = cell["base"].shape[:2]
        col, row = places[k]
        if im:
            part = np.asarray(uv[sel], np.float64)
            outside = np.any((part < -1e-6) | (part > 1 + 1e-6), axis=1)
            wrapped += int(outside.sum())
            part = np.where(outside[:, None], np.mod(part, 1.0), np.clip(part, 0.0, 1.0))
        else:
            part = np.full((int(sel.sum()), 2), 0.5)
        new_uv[sel, 0] = (col + part[:, 0] * w) / width
        new_uv[sel, 1] = (row + part[:, 1] * h) / height
    opaque = all(cell["base"][..., 3].min() == 255 for cell in cells)
    shared = _shared_maps(looks)
    made = {kind: atlases[kind][0][..., :3].copy() for kind in kinds}
    maps = MaterialMaps(
        normal=made.get("normal"), metallic_roughness=made.get("metallic_roughness"),
        metallic=1.0 if "metallic_roughness" in made else shared.metallic,
        roughness=1.0 if "metallic_roughness" in made else shared.roughness,
        occlusion=made.get("occlusion"), emissive=made.get("emissive"),
        emissive_factor=(1.0, 1.0, 1.0) if "emissive" in made else shared.emissive_factor)
    return Combined(new_uv, colors, atlas[..., :3].copy() if opaque else atlas, (1.0, 1.0, 1.0, 1.0), wrapped,
                    cutoff, approximated, sides, maps)


__all__ = ["Combined", "Look", "combine_looks", "mask_cutoff", "pack_images"]
