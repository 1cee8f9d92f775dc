// Parse an AsyncAPI document with the official parser (@asyncapi/parser: the AsyncAPI
// JSON Schema of its version, reference resolution, the Spectral rules of AsyncAPI) and
// print {"parsed": bool, "diagnostics": [{code, severity, message, path}]} as JSON.
// Severity: 0 error, 1 warning, 2 information, 3 hint. Usage: node validate.mjs FILE
import { readFileSync } from "node:fs";
import { Parser } from "@asyncapi/parser";

const text = readFileSync(process.argv[2], "utf8");
const { document, diagnostics } = await new Parser().parse(text);
const found = diagnostics.map((d) => ({
  code: d.code,
  severity: d.severity,
  message: d.message,
  path: d.path.join("/"),
}));
process.stdout.write(JSON.stringify({ parsed: document !== undefined, diagnostics: found }) + "\n");
