# Shaded preview of a face-model level written by `examples/dump_obj.rs` (visual check of
# the subdivision), coloured by region. Usage: render_preview.py face_fine.obj regions.txt out.png
import sys, numpy as np, trimesh
from PIL import Image
m = trimesh.load(sys.argv[1], process=False)
reg = np.loadtxt(sys.argv[2], dtype=int)
V, F = m.vertices, m.faces
pal = np.array([(255,0,0),(128,0,0),(255,160,0),(160,100,0),(0,200,0),(0,100,0),(0,0,255),(0,200,255),(255,0,255),(255,255,0),(150,150,0),(120,60,200),(60,30,100),(200,200,200)], float)
W = 700; s = W / 180.0
img = np.zeros((W, W, 3)); zb = np.full((W, W), -1e9)
n = m.face_normals
light = np.array([0.3, 0.3, 1.0]); light /= np.linalg.norm(light)
for f, nn in zip(F, n):
    shade = max(0.15, float(nn @ light))
    c = pal[reg[f]].mean(0) / 255 * shade
    P = V[f]; px = (P[:, 0] * s + W / 2); py = (W / 2 - (P[:, 1] - 0) * s)
    x0, x1 = int(max(0, px.min())), int(min(W - 1, px.max() + 1)); y0, y1 = int(max(0, py.min())), int(min(W - 1, py.max() + 1))
    if x1 < x0 or y1 < y0: continue
    xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
    d = (py[1] - py[2]) * (px[0] - px[2]) + (px[2] - px[1]) * (py[0] - py[2])
    if abs(d) < 1e-12: continue
    a = ((py[1] - py[2]) * (xs - px[2]) + (px[2] - px[1]) * (ys - py[2])) / d
    b = ((py[2] - py[0]) * (xs - px[2]) + (px[0] - px[2]) * (ys - py[2])) / d
    g = 1 - a - b
    inside = (a >= 0) & (b >= 0) & (g >= 0)
    z = a * P[0, 2] + b * P[1, 2] + g * P[2, 2]
    yy, xx = ys[inside], xs[inside]; zz = z[inside]
    ok = zz > zb[yy, xx]
    zb[yy[ok], xx[ok]] = zz[ok]; img[yy[ok], xx[ok]] = c
Image.fromarray((img * 255).astype(np.uint8)).save(sys.argv[3])
