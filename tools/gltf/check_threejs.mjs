// Loads a faceflow .glb with three.js's GLTFLoader (in node, no rendering) and checks
// that the animation plays the frames: at t_k = k / fps, morph target k has influence 1
// and all others 0; half-way between keyframes (LINEAR) the two neighbours share it.
// Usage: node tools/check_threejs.mjs FILE.glb FPS
import { readFile } from 'node:fs/promises';
import * as THREE from 'three';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';

const [file, fpsArg] = process.argv.slice(2);
const fps = Number(fpsArg ?? 30);
const buf = await readFile(file);
const ab = buf.buffer.slice(buf.byteOffset, buf.byteOffset + buf.byteLength);
const gltf = await new Promise((res, rej) => new GLTFLoader().parse(ab, '', res, rej));
let mesh = null;
gltf.scene.traverse((o) => { if (o.isMesh) mesh = o; });
if (!mesh) throw new Error('no mesh');
const names = Object.keys(mesh.morphTargetDictionary ?? {});
const n = mesh.morphTargetInfluences.length;
const clip = gltf.animations[0];
console.log(`mesh '${mesh.name}': ${mesh.geometry.attributes.position.count} vertices, ${n} morph targets (${names[0]} .. ${names[names.length - 1]}), clip '${clip.name}' ${clip.duration.toFixed(4)} s, tracks ${clip.tracks.map((t) => t.name + ':' + t.getInterpolation()).join(', ')}`);
const mixer = new THREE.AnimationMixer(gltf.scene);
const action = mixer.clipAction(clip);
// Play once and hold the last frame (the default LoopRepeat wraps t = duration to 0).
action.setLoop(THREE.LoopOnce);
action.clampWhenFinished = true;
action.play();
let worst = 0;
for (let k = 0; k < n; k++) {
  mixer.setTime(k / fps);
  mesh.morphTargetInfluences.forEach((w, j) => { worst = Math.max(worst, Math.abs(w - (j === k ? 1 : 0))); });
  if (k + 1 < n && clip.tracks[0].getInterpolation() === THREE.InterpolateLinear) {
    mixer.setTime((k + 0.5) / fps);
    mesh.morphTargetInfluences.forEach((w, j) => {
      const want = j === k || j === k + 1 ? 0.5 : 0;
      worst = Math.max(worst, Math.abs(w - want));
    });
  }
}
console.log(`largest influence error over all keyframes and midpoints: ${worst.toExponential(2)}`);
process.exit(worst < 1e-4 && names.length === n ? 0 : 1);
