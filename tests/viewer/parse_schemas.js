// Runs a Foxglove viewer's own JSON-schema parser (parseJsonSchema, from a published build of the viewer)
// on schemas given on stdin, and prints one JSON line per schema: {name, ok, error, types}.
// usage: node parse_schemas.js BUNDLE.js < [{"name":..., "schema":{...}, "sample":{...}?}, ...]
// The function is taken from the bundle's text as shipped (never a copy of ours); it needs only the
// base64 helpers of @protobufjs/base64, given here from Node's Buffer.
"use strict";
const fs = require("fs");
const vm = require("vm");

function extractFunction(text, name) {
  const start = text.indexOf(`function ${name}(`);
  if (start < 0) throw new Error(`${name} not found in the bundle`);
  let depth = 0;
  for (let k = text.indexOf("{", start); k < text.length; k++) {
    if (text[k] === "{") depth++;
    else if (text[k] === "}" && --depth === 0) return text.slice(start, k + 1);
  }
  throw new Error(`${name}: unbalanced braces`);
}

const base64 = {
  length: (s) => Buffer.from(s, "base64").length,
  decode: (s, out, offset) => { const b = Buffer.from(s, "base64"); out.set(b, offset); return b.length; },
};
const source = extractFunction(fs.readFileSync(process.argv[2], "utf8"), "parseJsonSchema");
const context = vm.createContext({ base64, Map, Error, JSON, Object, Array, Uint8Array });
const parseJsonSchema = vm.runInContext(`(${source})`, context);

const cases = JSON.parse(fs.readFileSync(0, "utf8"));
for (const c of cases) {
  try {
    const { datatypes, postprocessValue } = parseJsonSchema(c.schema, c.name);
    if (c.sample !== undefined) postprocessValue(c.sample);
    const types = {};
    for (const [k, v] of datatypes) types[k] = v.definitions.map((f) => `${f.name}:${f.type}${f.isArray ? "[]" : ""}`);
    console.log(JSON.stringify({ name: c.name, ok: true, types }));
  } catch (e) {
    console.log(JSON.stringify({ name: c.name, ok: false, error: String(e.message || e) }));
  }
}
