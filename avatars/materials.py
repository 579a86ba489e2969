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
  (:func:`mask_cutoff`).

Written here: trimesh's ``material.pack`` packs too, but it multiplies base-colour
factors into the sRGB values (a factor of 0.5 on full green gives 128 where a glTF
viewer shows 188) and wraps every coordinate without saying so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .srgb import linear_to_srgb, srgb_to_linear


@dataclass(frozen=True, eq=False)
class Look:
    """One part's material: ``texture`` (H, W, 3 or 4) uint8 sRGB or None, the
    base-colour ``factor`` (4,) linear RGBA, glTF's ``alpha_mode`` ("OPAQUE": alpha
    ignored, "MASK": cut out below ``alpha_cutoff``, "BLEND": blended), and whether the
    back of its triangles is drawn (``double_sided``: the mesh of several looks is
    double-sided if any of them is, as drawing a back face loses nothing)."""

    texture: np.ndarray | None
    factor: tuple = (1.0, 1.0, 1.0, 1.0)
    alpha_mode: str = "OPAQUE"
    alpha_cutoff: float = 0.5
    double_sided: bool = False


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


def pack_images(images: list[np.ndarray], padding: int = 4):
    """Pack (H_k, W_k, 4) images into one atlas, in rows, tallest first, each grown by
    ``padding`` texels copied from its border. Returns the atlas (H, W, 4) uint8, sides
    powers of two, and the (K, 2) column and row of each image's first texel."""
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
    atlas = np.zeros((height, width, 4), np.uint8)
    for k, im in enumerate(images):
        x, y = places[k]
        h, w = sizes[k]
        atlas[y:y + h, x:x + w] = np.pad(im, ((p, p), (p, p), (0, 0)), mode="edge")
    return atlas, places + p


def combine_looks(looks: list[Look], vertex_look: np.ndarray, uv: np.ndarray | None,
                  colors: np.ndarray | None, *, padding: int = 4, max_size: int = 8192) -> Combined:
    """One mesh's appearance from the ``looks`` of its parts (module doc); one look is
    kept as it is (its texture needs ``uv``).

    vertex_look: (V,) index into ``looks`` of each vertex's part; uv: (V, 2) glTF
    texture coordinates (origin top-left) or None; colors: (V, 4) uint8 sRGB or None.
    An atlas wider or taller than ``max_size`` is packed again from images halved in
    size until it fits."""
    vertex_look = np.asarray(vertex_look, np.int64)
    n = len(vertex_look)
    cutoff, approximated = mask_cutoff(looks)
    sides = any(lk.double_sided for lk in looks)
    if len(looks) == 1:
        texture = looks[0].texture if uv is not None else None
        return Combined(uv, colors, texture, tuple(looks[0].factor), 0, cutoff, approximated, sides)
    opaque_look = np.array([lk.alpha_mode == "OPAQUE" for lk in looks])
    if cutoff is not None and colors is not None:
        colors = colors.copy()
        colors[opaque_look[vertex_look], 3] = 255
    textured = [lk.texture is not None and uv is not None for lk in looks]
    if not any(textured):
        rgba = np.ones((n, 4))
        if colors is not None:
            rgba[:, :3] = srgb_to_linear(colors[:, :3] / 255.0)
            rgba[:, 3] = colors[:, 3] / 255.0
        rgba *= np.array([lk.factor for lk in looks], np.float64)[vertex_look]
        rgba[opaque_look[vertex_look], 3] = 1.0
        rgba[:, :3] = linear_to_srgb(np.clip(rgba[:, :3], 0.0, 1.0))
        out = np.round(np.clip(rgba, 0.0, 1.0) * 255).astype(np.uint8)
        return Combined(uv, out, None, (1.0, 1.0, 1.0, 1.0), 0, cutoff, approximated, sides)
    images = [_times_factor(lk.texture, lk.factor) if t
              else _times_factor(np.full((SOLID, SOLID, 4), 255, np.uint8), lk.factor)
              for lk, t in zip(looks, textured)]
    for im, lk in zip(images, looks):
        if lk.alpha_mode == "OPAQUE":
            im[..., 3] = 255
    while True:
        atlas, places = pack_images(images, padding)
        if max(atlas.shape[:2]) <= max_size:
            break
        from PIL import Image

        images = [im if not t else np.asarray(Image.fromarray(im).resize(
            (max(1, im.shape[1] // 2), max(1, im.shape[0] // 2)), Image.Resampling.LANCZOS))
            for im, t in zip(images, textured)]
    height, width = atlas.shape[:2]
    new_uv = np.zeros((n, 2), np.float32)
    wrapped = 0
    for k, (im, t) in enumerate(zip(images, textured)):
        sel = vertex_look == k
        h, w = im.shape[:2]
        col, row = places[k]
        if t:
            part = np.asarray(uv[sel], np.float64)
            outside = np.any((part < -1e-6) | (part > 1 + 1e-6), axis=1)
            wrapped += int(outside.sum())
            part = np.where(outside[:, None], np.mod(part, 1.0), np.clip(part, 0.0, 1.0))
        else:
            part = np.full((int(sel.sum()), 2), 0.5)
        new_uv[sel, 0] = (col + part[:, 0] * w) / width
        new_uv[sel, 1] = (row + part[:, 1] * h) / height
    opaque = all(im[..., 3].min() == 255 for im in images)
    return Combined(new_uv, colors, atlas[..., :3].copy() if opaque else atlas, (1.0, 1.0, 1.0, 1.0), wrapped,
                    cutoff, approximated, sides)


__all__ = ["Combined", "Look", "combine_looks", "mask_cutoff", "pack_images"]
