// Validate one .glb/.gltf file with the Khronos glTF-Validator; print its JSON report.
// Usage: NODE_PATH=<dir holding gltf-validator> node validate_gltf.cjs FILE
// External resources (a .gltf's .bin) are read relative to FILE.
"use strict";
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");

const file = process.argv[2];
const dir = path.dirname(file);
validator
  .validateBytes(new Uint8Array(fs.readFileSync(file)), {
    uri: path.basename(file),
    maxIssues: 0,
    externalResourceFunction: (uri) =>
      new Promise((resolve, reject) => {
        fs.readFile(path.join(dir, decodeURIComponent(uri)), (err, data) =>
          err ? reject(err.toString()) : resolve(new Uint8Array(data)));
      }),
  })
  .then((report) => {
    process.stdout.write(JSON.stringify(report));
  })
  .catch((error) => {
    process.stderr.write(`validation failed: ${error}\n`);
    process.exit(2);
  });
