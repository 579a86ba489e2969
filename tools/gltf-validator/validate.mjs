// Runs the Khronos glTF validator on each file named on the command line and
// prints one JSON report per file (an array), for avatars/validation.py to read.
// Exit code: 0 when every file has 0 errors, 1 otherwise, 2 on bad usage.
import { readFile } from 'node:fs/promises';
import path from 'node:path';
import validator from 'gltf-validator';

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error('usage: node validate.mjs FILE.glb|FILE.gltf ...');
  process.exit(2);
}

let failed = false;
const reports = [];
for (const file of files) {
  const bytes = new Uint8Array(await readFile(file));
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 200,
    externalResourceFunction: (uri) =>
      readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)))
        .then((b) => new Uint8Array(b)),
  });
  const issues = report.issues;
  if (issues.numErrors > 0) failed = true;
  reports.push({
    file,
    numErrors: issues.numErrors,
    numWarnings: issues.numWarnings,
    numInfos: issues.numInfos,
    messages: issues.messages.map((m) => ({
      code: m.code, message: m.message, severity: m.severity, pointer: m.pointer ?? null,
    })),
  });
}
console.log(JSON.stringify(reports, null, 1));
process.exit(failed ? 1 : 0);
