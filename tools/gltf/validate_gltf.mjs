// Validates a .glb/.gltf file with the official Khronos glTF validator.
// Usage: node tools/validate_gltf.mjs FILE [FILE ...]
// Prints each report as JSON; exits 1 if any file has an error (or cannot be read).
import { readFile } from 'node:fs/promises';
import path from 'node:path';
import { createRequire } from 'node:module';

const require = createRequire(import.meta.url);
const validator = require('gltf-validator');

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error('usage: node validate_gltf.mjs FILE [FILE ...]');
  process.exit(2);
}
let failed = false;
for (const file of files) {
  try {
    const data = new Uint8Array(await readFile(file));
    const report = await validator.validateBytes(data, {
      uri: path.basename(file),
      maxIssues: 1000,
      externalResourceFunction: (uri) =>
        readFile(path.resolve(path.dirname(file), decodeURIComponent(uri))).then((b) => new Uint8Array(b)),
    });
    console.log(JSON.stringify(report, null, 2));
    const i = report.issues;
    console.error(`${file}: ${i.numErrors} errors, ${i.numWarnings} warnings, ${i.numInfos} infos, ${i.numHints} hints`);
    if (i.numErrors > 0) failed = true;
  } catch (e) {
    console.error(`${file}: validation failed: ${e}`);
    failed = true;
  }
}
process.exit(failed ? 1 : 0);
