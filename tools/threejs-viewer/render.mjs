// Draws one glTF file with three.js's GLTFLoader, each material's base colour (factor x
// texture x COLOR_0) without lighting so that colours can be compared (or lit by one
// white directional light, Lambert, to compare normals), and posts
// {"image": a PNG data URL, "vrm": what three-vrm read or null} as JSON to /result, or
// "ERROR <message>" when anything fails. Query parameters:
//   file: URL of the .glb / .vrm; size: W,H pixels; eye, target: x,y,z metres;
//   fov: vertical field of view, degrees; near, far: clip distances, metres;
//   clip (a name) or clipIndex, and time: an animation to pose the file at, and the
//   time in seconds (neither: the file's own node transforms, its rest pose);
//   anisotropy: the textures' anisotropic filtering (default three.js's, 1);
//   trilinear: 1 samples every texture trilinearly, whatever the file's sampler says;
//   light: x,y,z towards a white directional light: Lambert shading, the base colour
//   times the cosine of the angle between normal and light (nothing else lights it);
//   maps: 1 (with light) shades with the file's normal maps and adds its emissive
//   colour and maps;
//   vrm: 1 loads the file with pixiv's three-vrm (VRMLoaderPlugin; VRM 1.0 or 0.x), as
//   VRM web apps do, reports its meta and humanoid bones, and poses its normalised humanoid by
//   vrmPose: JSON {VRM bone name: [x, y, z, w]} (rotations of the normalised bones,
//   whose rest is the T-pose with axes along the world's), or by
//   vrma: URL of a VRM Animation (.vrma) played on it with pixiv's three-vrm-animation
//   (VRMAnimationLoaderPlugin, createVRMAnimationClip) at vrmaTime seconds; the answer
//   then holds every human bone's world position ("positions").
// The background is transparent: alpha 0 where nothing was drawn.
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { MeshoptDecoder } from "three/addons/libs/meshopt_decoder.module.js";
import { VRMLoaderPlugin, VRMMetaLoaderPlugin } from "@pixiv/three-vrm";
import { VRMAnimationLoaderPlugin, createVRMAnimationClip } from "@pixiv/three-vrm-animation";

const post = (body) => fetch("/result", { method: "POST", body });
window.addEventListener("error", (e) => post("ERROR " + e.message));
window.addEventListener("unhandledrejection", (e) => post("ERROR " + (e.reason?.message ?? e.reason)));

const q = new URLSearchParams(location.search);
const vec = (key) => q.get(key).split(",").map(Number);
const [width, height] = vec("size");

const renderer = new THREE.WebGLRenderer({ antialias: false, alpha: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(1);
renderer.setSize(width, height);
renderer.setClearColor(0x000000, 0);
document.body.appendChild(renderer.domElement);

const loader = new GLTFLoader().setMeshoptDecoder(MeshoptDecoder);   // EXT_meshopt_compression files
const asVrm = q.get("vrm") === "1";
if (asVrm) {
  loader.register((parser) => new VRMLoaderPlugin(parser, {
    metaPlugin: new VRMMetaLoaderPlugin(parser, { needThumbnailImage: true }),
  }));
}
const gltf = await loader.loadAsync(q.get("file"));
const scene = new THREE.Scene();
scene.add(gltf.scene);
let vrmInfo = null;
if (asVrm) {
  const vrm = gltf.userData.vrm;
  if (!vrm) throw new Error("three-vrm found no VRM in the file");
  const pose = JSON.parse(q.get("vrmPose") ?? "{}");
  for (const [bone, quat] of Object.entries(pose)) {
    const node = vrm.humanoid.getNormalizedBoneNode(bone);
    if (!node) throw new Error(`three-vrm: the humanoid has no ${bone}`);
    node.quaternion.fromArray(quat);
  }
  let positions = null;
  if (q.has("vrma")) {
    const motionLoader = new GLTFLoader();
    motionLoader.register((parser) => new VRMAnimationLoaderPlugin(parser));
    const motion = await motionLoader.loadAsync(q.get("vrma"));
    const animations = motion.userData.vrmAnimations;
    if (!animations?.length) throw new Error("three-vrm-animation found no VRM Animation in the file");
    const mixer = new THREE.AnimationMixer(vrm.scene);
    mixer.clipAction(createVRMAnimationClip(animations[0], vrm)).play();
    mixer.setTime(Number(q.get("vrmaTime") ?? 0));
  }
  vrm.update(0);
  if (q.has("vrma")) {
    vrm.scene.updateMatrixWorld(true);
    positions = {};
    for (const bone of Object.keys(vrm.humanoid.humanBones)) {
      const node = vrm.humanoid.getRawBoneNode(bone);
      if (node) positions[bone] = node.getWorldPosition(new THREE.Vector3()).toArray();
    }
  }
  // The meta as three-vrm read it (VRM 1.0: name, authors...; 0.x: title, author...),
  // without its thumbnail image, and the human bones it found.
  const meta = Object.entries(vrm.meta).filter(([, v]) => v === null || typeof v !== "object" || Array.isArray(v));
  const thumb = vrm.meta.thumbnailImage ?? vrm.meta.texture?.image;    // VRM 1.0 / 0.x
  vrmInfo = {
    ...Object.fromEntries(meta),
    thumbnail: thumb ? [thumb.width, thumb.height] : null,
    bones: Object.keys(vrm.humanoid.humanBones).filter((b) => vrm.humanoid.getRawBoneNode(b)),
    positions,
  };
}
gltf.scene.traverse((node) => {
  if (!node.isMesh) return;
  node.frustumCulled = false;        // a skinned mesh's bounds are its rest pose's
  const map = node.material.map;
  if (map && q.has("anisotropy")) {
    map.anisotropy = Math.min(Number(q.get("anisotropy")), renderer.capabilities.getMaxAnisotropy());
  }
  if (map && q.get("trilinear") === "1") {
    map.minFilter = THREE.LinearMipmapLinearFilter;
    map.magFilter = THREE.LinearFilter;
  }
  const m = node.material;
  const Material = q.has("light") ? THREE.MeshLambertMaterial : THREE.MeshBasicMaterial;
  const params = { map: m.map, color: m.color, vertexColors: m.vertexColors };
  if (q.get("maps") === "1" && q.has("light")) {
    // The file's normal and emissive maps too (Lambert reads both; three.js derives
    // the tangent frame from screen-space derivatives where the file has no tangents).
    Object.assign(params, { normalMap: m.normalMap, normalScale: m.normalScale,
                            emissiveMap: m.emissiveMap, emissive: m.emissive,
                            emissiveIntensity: m.emissiveIntensity });
  }
  node.material = new Material(params);
});
if (q.has("clip") || q.has("clipIndex")) {
  const clip = q.has("clip") ? gltf.animations.find((c) => c.name === q.get("clip"))
                             : gltf.animations[Number(q.get("clipIndex"))];
  if (!clip) {
    throw new Error(`no animation ${q.get("clip") ?? "#" + q.get("clipIndex")} ` +
                    `(the file has ${gltf.animations.length}: ${gltf.animations.map((c) => c.name)})`);
  }
  const mixer = new THREE.AnimationMixer(gltf.scene);
  mixer.clipAction(clip).play();
  mixer.setTime(Number(q.get("time") ?? 0));
}
if (q.has("light")) {
  // three.js's Lambert term is albedo / pi times the light's intensity: pi gives albedo x cos.
  const sun = new THREE.DirectionalLight(0xffffff, Math.PI);
  sun.position.fromArray(vec("light"));
  scene.add(sun);
}
const camera = new THREE.PerspectiveCamera(Number(q.get("fov")), width / height, Number(q.get("near")), Number(q.get("far")));
camera.position.fromArray(vec("eye"));
camera.lookAt(new THREE.Vector3().fromArray(vec("target")));
renderer.render(scene, camera);
await post(JSON.stringify({ image: renderer.domElement.toDataURL("image/png"), vrm: vrmInfo }));
