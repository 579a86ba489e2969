// Compresses the geometry of a glTF/GLB file as tools in the wild do, so that tests can
// read such files: node compress.mjs IN.glb OUT.glb draco|meshopt
//   draco: KHR_draco_mesh_compression (Google's draco3dgltf encoder, edgebreaker,
//          positions quantised to 14 bits, normals 10, texture coordinates 12, other
//          attributes such as joints and weights 8 bits);
//   meshopt: EXT_meshopt_compression (zeux's meshoptimizer encoder, lossless here:
//          the attributes keep their types, only the buffer views are compressed).
// glTF-Transform's core and extensions do the reading and writing.
import { NodeIO } from "@gltf-transform/core";
import { KHRDracoMeshCompression, EXTMeshoptCompression, ALL_EXTENSIONS } from "@gltf-transform/extensions";
import draco3d from "draco3dgltf";
import { MeshoptEncoder, MeshoptDecoder } from "meshoptimizer";

const [input, output, how] = process.argv.slice(2);
if (!input || !output || !["draco", "meshopt"].includes(how)) {
  console.error("usage: node compress.mjs IN.glb OUT.glb draco|meshopt");
  process.exit(2);
}
await MeshoptEncoder.ready;
await MeshoptDecoder.ready;
const io = new NodeIO().registerExtensions(ALL_EXTENSIONS).registerDependencies({
  "draco3d.encoder": await draco3d.createEncoderModule(),
  "draco3d.decoder": await draco3d.createDecoderModule(),
  "meshopt.encoder": MeshoptEncoder,
  "meshopt.decoder": MeshoptDecoder,
});
const doc = await io.read(input);
if (how === "draco") {
  doc.createExtension(KHRDracoMeshCompression).setRequired(true).setEncoderOptions({
    method: KHRDracoMeshCompression.EncoderMethod.EDGEBREAKER,
    quantizationBits: { POSITION: 14, NORMAL: 10, TEX_COORD: 12, COLOR: 8, GENERIC: 12 },
  });
} else {
  doc.createExtension(EXTMeshoptCompression).setRequired(true).setEncoderOptions({
    method: EXTMeshoptCompression.EncoderMethod.QUANTIZE,
  });
}
await io.write(output, doc);
