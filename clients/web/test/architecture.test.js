// The decoder's modules are pure (clients/web/README.md): they import only each other, and
// never name the DOM, the socket, the clock or three.js, so node runs them as the browser does.

import assert from 'node:assert/strict';
import { readFileSync } from 'node:fs';
import { test } from 'node:test';

const PURE = ['msgpack.js', 'protocol.js', 'kinematics.js'];
const FORBIDDEN = /\b(window|document|WebSocket|performance|Date\.now|setTimeout|setInterval|fetch|requestAnimationFrame)\b/;

for (const name of PURE) {
  test(`src/${name} is pure`, () => {
    const src = readFileSync(new URL(`../src/${name}`, import.meta.url), 'utf8');
    const code = src.split('\n').filter((line) => !line.trim().startsWith('//')).join('\n');
    const imports = [...code.matchAll(/^\s*import\b[^'"]*['"]([^'"]+)['"]/gm)].map((m) => m[1]);
    for (const spec of imports) assert.ok(PURE.includes(spec.replace(/^\.\//, '')), `${name} imports ${spec}`);
    const bad = code.match(FORBIDDEN);
    assert.equal(bad, null, `${name} uses ${bad?.[0]}`);
  });
}
