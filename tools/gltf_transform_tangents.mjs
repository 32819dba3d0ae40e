// Independent TANGENT writer for tools/make_gltf_fixtures.py --gltf-transform.
//
// Reads a GLB, unwelds it and lets glTF-Transform (@gltf-transform/functions `tangents`, which
// runs the npm `mikktspace` package and applies glTF's sign itself) write TANGENT, then writes
// the GLB with glTF-Transform's own writer. Nothing of ours is involved: the file checks our
// reader, our sign convention (vertex_tsign = -w) and our MikkTSpace against another tool.
//
// usage: node gltf_transform_tangents.mjs IN.glb OUT.glb   (NODE_PATH: the node_modules dir)
import { createRequire } from 'module';
const require = createRequire(process.env.NODE_PATH.split(':')[0] + '/');
const { NodeIO } = require('@gltf-transform/core');
const { unweld, tangents } = require('@gltf-transform/functions');
const mikktspace = require('mikktspace');

const [inPath, outPath] = process.argv.slice(2);
const io = new NodeIO();
const doc = await io.read(inPath);
await doc.transform(unweld(), tangents({ generateTangents: mikktspace.generateTangents,
                                         overwrite: true }));
await io.write(outPath, doc);
