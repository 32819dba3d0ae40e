// Reference MikkTSpace tangents for tools/make_mikktspace_fixtures.py.
//
// Runs the npm package `mikktspace` (Don McCurdy's WebAssembly build of the Rust crate
// `mikktspace` 0.3, a translation of Morten Mikkelsen's mikktspace.c; it is what
// glTF-Transform uses) on an unindexed triangle soup.
//
// usage: node mikktspace_reference.js IN.bin OUT.bin
//   IN.bin : uint32 T, then float32 positions[9T], normals[9T], texcoords[6T]
//   OUT.bin: float32 tangents[12T] (x, y, z, w per corner, genTangSpaceDefault)
// The package is found through NODE_PATH (see make_mikktspace_fixtures.py).
'use strict';
const fs = require('fs');
const { generateTangents } = require('mikktspace');

const [inPath, outPath] = process.argv.slice(2);
const buf = fs.readFileSync(inPath);
const data = new Uint8Array(buf.buffer, buf.byteOffset, buf.byteLength).slice().buffer;
const T = new Uint32Array(data, 0, 1)[0];
let off = 4;
const take = (n) => { const a = new Float32Array(data, off, n); off += 4 * n; return a; };
const positions = take(9 * T), normals = take(9 * T), texcoords = take(6 * T);
const tangents = generateTangents(positions, normals, texcoords);
if (tangents.length !== 12 * T) {
  console.error(`mikktspace returned ${tangents.length} values, expected ${12 * T}`);
  process.exit(1);
}
fs.writeFileSync(outPath, Buffer.from(tangents.buffer, tangents.byteOffset, tangents.byteLength));
