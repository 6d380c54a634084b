# Prototype of the region rules of face.model (level 0, MediaPipe cm units), with a preview image.
# Usage: python3 tools/regions_preview.py out.png
import numpy as np, json, sys
from PIL import Image, ImageDraw
D = 'datasets/mediapipe-face/'
V = []; F = []
for l in open(D + 'canonical_face_model.obj'):
    s = l.split()
    if s and s[0] == 'v': V.append([float(x) for x in s[1:4]])
    if s and s[0] == 'f': F.append([int(x.split('/')[0]) - 1 for x in s[1:]])
V = np.array(V); F = np.array(F)
fp = json.load(open(D + 'feature_points.json'))
L = fp['ordered_loops']
n = len(V)
x, y, z = V.T
def dist_to(S):
    return np.min(np.linalg.norm(V[:, None, :] - V[None, S, :], axis=2), axis=1)
def inpoly(P):
    P = V[P][:, :2]; res = np.zeros(n, bool)
    for i in range(n):
        px, py = x[i], y[i]; c = False
        for j in range(len(P)):
            (x1, y1), (x2, y2) = P[j], P[j - 1]
            if (y1 > py) != (y2 > py) and px < (x2 - x1) * (py - y1) / (y2 - y1) + x1: c = not c
        res[i] = c
    return res
names = ['lips_upper','lips_lower','mouth_corner_L','mouth_corner_R','cheek_L','cheek_R','jaw','chin','nose','eye_L','eye_R','brow_L','brow_R','forehead']
reg = -np.ones(n, int)
def setr(mask, name):
    m = mask & (reg < 0); reg[m] = names.index(name)
setr(dist_to(L['right_eye']) <= 1.0, 'eye_R'); setr(dist_to(L['left_eye']) <= 1.0, 'eye_L')
setr(dist_to(L['right_eyebrow_upper'] + L['right_eyebrow_lower']) <= 1.0, 'brow_R')
setr(dist_to(L['left_eyebrow_upper'] + L['left_eyebrow_lower']) <= 1.0, 'brow_L')
setr(np.linalg.norm(V - V[61], axis=1) <= 0.9, 'mouth_corner_R'); setr(np.linalg.norm(V - V[291], axis=1) <= 0.9, 'mouth_corner_L')
lips = inpoly(L['lips_outer']); lips[L['lips_outer']] = True
inner = L['lips_inner']; i78 = inner.index(78); i308 = inner.index(308)
low = inner[i78:i308 + 1]; up = inner[i308:] + [78]
def interp(ch, q):
    P = V[ch]; o = np.argsort(P[:, 0]); return np.interp(q, P[o, 0], P[o, 1])
mid = 0.5 * (interp(up, x) + interp(low, x))
setr(lips & (y > mid), 'lips_upper'); setr(lips & (y <= mid), 'lips_lower')
setr((np.abs(x) <= 1.0) & (y <= V[2, 1]) & (y >= V[0, 1]), 'lips_upper')
yn, ya, ys = V[168, 1], V[98, 1], V[2, 1]
w = np.where(y > ya, 0.9 + (1.6 - 0.9) * (yn - y) / (yn - ya), 1.6)
setr((np.abs(x) <= w) & (y <= yn) & (y >= ys - 0.2), 'nose')
setr(y >= yn, 'forehead')
setr((y < V[17, 1]) & (np.abs(x) <= V[291, 0]), 'chin')
setr(y < V[291, 1], 'jaw')
setr(x > 0, 'cheek_L'); setr(x < 0, 'cheek_R')
print('unassigned', (reg < 0).sum(), [ (nm, (reg == i).sum()) for i, nm in enumerate(names)])
pal = [(255,0,0),(128,0,0),(255,160,0),(160,100,0),(0,200,0),(0,100,0),(0,0,255),(0,200,255),(255,0,255),(255,255,0),(150,150,0),(120,60,200),(60,30,100),(200,200,200)]
S = 40; img = Image.new('RGB', (int(17 * S), int(19 * S)), 'black'); d = ImageDraw.Draw(img)
X = lambda p: ((p[0] + 8.5) * S, (9.5 - p[1]) * S)
rm = set(sum([v for k, v in fp['triangles_closing_holes'].items() if k != 'note'], []))
for i, f in enumerate(F):
    if i in rm: continue
    d.line([X(V[f[0]]), X(V[f[1]]), X(V[f[2]]), X(V[f[0]])], fill=(60, 60, 60))
for i in range(n):
    c = pal[reg[i]] if reg[i] >= 0 else (255, 255, 255)
    px, py = X(V[i]); d.ellipse([px - 5, py - 5, px + 5, py + 5], fill=c)
img.save(sys.argv[1] if len(sys.argv) > 1 else '/tmp/regions.png')
