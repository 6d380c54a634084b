"""How many camera pixels the face covers in the default rig (issue 3: about 75K).

Projects frame 0 of each subject through the default camera (fx = fy = 1380, centre
255.5, 512 x 512; lens distortion, about 2 px at the corners, ignored) and counts the
pixels inside the projected triangles, for two surfaces:
  - the generic face model as fitted by fit.initial (the face proper: brows to chin,
    cheek to cheek; what the tracker and the paper's 75K points cover), and
  - the whole ICT light face area (forehead top, ears and neck included).
Inputs come from tools/face-pixels.toml (see there).
"""
import pathlib

import numpy as np
import pyarrow.parquet as pq
from skimage.draw import polygon

OUT = pathlib.Path(__file__).resolve().parent / "out"
FX, C, SIZE = 1380.0, 255.5, 512


def pixels(mesh, faces, subject, frame=0):
    m = pq.read_table(OUT / mesh).to_pydict()
    f = pq.read_table(OUT / faces).to_pydict()
    sel = (np.array(m["subject"]) == subject) & (np.array(m["frame"]) == frame)
    order = np.argsort(np.array(m["vertex"])[sel])
    p = np.stack([np.array(m[k])[sel][order] for k in "xyz"], 1)
    u = FX * p[:, 0] / p[:, 2] + C
    v = FX * p[:, 1] / p[:, 2] + C
    img = np.zeros((SIZE, SIZE), bool)
    for t in np.stack([f["a"], f["b"], f["c"]], 1):
        rr, cc = polygon(v[t], u[t], shape=img.shape)
        img[rr, cc] = True
    return int(img.sum())


if __name__ == "__main__":
    subjects = sorted(set(pq.read_table(OUT / "fit-mesh.parquet").column("subject").to_pylist()))
    for s in subjects:
        face = pixels("fit-mesh.parquet", "fine-faces.parquet", s)
        head = pixels("truth-mesh.parquet", "truth-faces.parquet", s)
        print(f"{s}: fitted generic face {face} px, whole ICT face area {head} px")
