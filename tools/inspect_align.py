# Cross-check: align MediaPipe canonical feature points to the ICT Multi-PIE-68 landmark vertices.
import numpy as np, json, sys
D = 'datasets/'
def load(p):
    V = []
    for l in open(p):
        s = l.split()
        if s and s[0] == 'v':
            V.append([float(x) for x in s[1:4]])
    return np.array(V)
mp = load(D + 'mediapipe-face/canonical_face_model.obj') * 10
ict = load(D + 'ict-face-light/face_neutral.obj') * 10
lm = json.load(open(D + 'ict-face-light/shapes.json'))['landmarks_multipie68']
pairs = [(152, 8), (168, 27), (4, 30), (2, 33), (98, 31), (327, 35), (33, 36), (133, 39), (362, 42), (263, 45),
         (107, 21), (105, 19), (70, 17), (336, 22), (334, 24), (300, 26), (61, 48), (291, 54), (0, 51), (17, 57),
         (13, 62), (14, 66), (78, 60), (308, 64)]
A = np.array([mp[a] for a, b in pairs]); B = np.array([ict[lm[b]] for a, b in pairs])
print('translation only (scale 10):', B.mean(0) - A.mean(0), 'rms', np.sqrt(((A + B.mean(0) - A.mean(0) - B) ** 2).sum(1).mean()))
ca, cb = A.mean(0), B.mean(0)
H = (A - ca).T @ (B - cb)
U, S, Vt = np.linalg.svd(H)
d = np.sign(np.linalg.det(Vt.T @ U.T))
R = Vt.T @ np.diag([1, 1, d]) @ U.T
ang = np.degrees(np.arccos((np.trace(R) - 1) / 2))
s = S.sum() / ((A - ca) ** 2).sum()
res = (s * (R @ (A - ca).T).T + cb - B)
print('similarity: scale', s, 'angle deg', ang, 'rms', np.sqrt((res ** 2).sum(1).mean()))
res = ((R @ (A - ca).T).T + cb - B)
print('rigid: rms', np.sqrt((res ** 2).sum(1).mean()), R)
for (a, b), r in zip(pairs, res): print(a, b, np.round(r, 1))
# Rigid fit with the scale fixed at 10 (cm -> mm), restricted to a rotation about X: report the
# pitch angle and translation used as FaceModelParams defaults.

th = np.degrees(np.arctan2(R[2, 1], R[1, 1]))
t = cb - R @ ca
print('pitch_deg', th, 'translation_mm', t)
