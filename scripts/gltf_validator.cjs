#!/usr/bin/env node
// Khronos glTF-Validator command line: `gltf_validator FILE.gltf|FILE.glb` prints the JSON report on stdout
// and exits 1 when the report has errors (2 on a usage or read failure). The npm package `gltf-validator`
// is a library only; `make tools` installs it under .tools/ and puts this script on .tools/bin.
'use strict';
const fs = require('fs');
const path = require('path');
const validator = require('gltf-validator');

async function main() {
  const file = process.argv[2];
  if (!file) {
    process.stderr.write('usage: gltf_validator FILE.gltf|FILE.glb\n');
    return 2;
  }
  const bytes = new Uint8Array(fs.readFileSync(file));
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 1000,
    externalResourceFunction: (uri) =>
      new Promise((resolve, reject) => {
        fs.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)), (err, data) =>
          err ? reject(err.toString()) : resolve(new Uint8Array(data)));
      }),
  });
  process.stdout.write(JSON.stringify(report, null, 2) + '\n');
  return report.issues.numErrors > 0 ? 1 : 0;
}

main().then((code) => process.exit(code), (err) => {
  process.stderr.write(`gltf_validator: ${err}\n`);
  process.exit(2);
});
