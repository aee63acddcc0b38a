#!/usr/bin/env node
// Print the Khronos glTF validator's JSON report for one .glb / .gltf file:
//   node tools/gltf_validate.mjs FILE
// The npm package gltf-validator is looked up in the repository's .tools/node_modules, where
// scripts/setup.sh installs it (pinned). Exit 0 with the report on stdout whatever the file's
// issues are; 64 on a bad command line, 66 for a missing file or validator.
import { createRequire } from "node:module";
import { readFile } from "node:fs/promises";
import path from "node:path";

const file = process.argv[2];
if (!file || process.argv.length > 3) {
  console.error("usage: node tools/gltf_validate.mjs FILE.glb");
  process.exit(64);
}

let validator;
try {
  validator = createRequire(new URL("../.tools/package.json", import.meta.url))("gltf-validator");
} catch {
  console.error("gltf-validator is not installed under .tools/: run `bash scripts/setup.sh`");
  process.exit(66);
}

let data;
try {
  data = new Uint8Array(await readFile(file));
} catch (err) {
  console.error(`cannot read ${file}: ${err.message}`);
  process.exit(66);
}

const dir = path.dirname(path.resolve(file));
const report = await validator.validateBytes(data, {
  uri: path.basename(file),
  maxIssues: 500,
  writeTimestamp: false,
  // external buffers / images of a .gltf next to it (a .glb written by deepcloth has none)
  externalResourceFunction: (uri) =>
    readFile(path.resolve(dir, decodeURIComponent(uri))).then((b) => new Uint8Array(b)),
});
process.stdout.write(JSON.stringify(report, null, 2) + "\n");
