"""Pictures of a traced view: diagnostic shading and the per-pixel cost heatmap (benchmark, CLI)."""

import numpy as np


def shade(scene, hits, d, width, height):
    """Diagnostic shading: |cos| between the geometric normal and the view ray (uint8, H x W)."""
    img = np.zeros(len(hits.prim), np.float32)
    h = hits.prim >= 0
    tv = scene.tri_vertices[hits.prim[h]].astype(np.float64)
    n = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    dn = d[h] / np.linalg.norm(d[h], axis=1, keepdims=True)
    img[h] = 0.15 + 0.85 * np.abs(np.einsum("ij,ij->i", n, dn))
    return (np.clip(img, 0, 1) * 255).astype(np.uint8).reshape(height, width)


def heat(cost, vmax, width, height):
    """Cost (cells/nodes + triangles) -> black-blue-red-yellow-white (uint8, H x W x 3)."""
    x = np.clip(np.asarray(cost, np.float64) / max(vmax, 1), 0, 1)
    stops = np.array([[0, 0, 0], [30, 30, 200], [220, 40, 40], [250, 220, 40], [255, 255, 255]], np.float64)
    pos = x * (len(stops) - 1)
    i = np.minimum(pos.astype(int), len(stops) - 2)
    f = (pos - i)[:, None]
    rgb = stops[i] * (1 - f) + stops[i + 1] * f
    return rgb.astype(np.uint8).reshape(height, width, 3)


def write_png(path, panels, width, height, vmax):
    """One row per panel (label, shaded, heatmap, mean cost): the shaded view beside its heatmap."""
    from PIL import Image, ImageDraw

    label_h = 14
    img = Image.new("RGB", (2 * width, len(panels) * (height + label_h)), (40, 40, 40))
    draw = ImageDraw.Draw(img)
    for r, (label, shaded, heatmap, mean_cost) in enumerate(panels):
        y = r * (height + label_h)
        draw.text((3, y + 1), f"{label}", fill=(255, 255, 255))
        draw.text((width + 3, y + 1), f"cost/ray mean {mean_cost:.1f} (scale 0..{vmax:.0f})", fill=(255, 255, 255))
        img.paste(Image.fromarray(shaded).convert("RGB"), (0, y + label_h))
        img.paste(Image.fromarray(heatmap), (width, y + label_h))
    img.save(path)
