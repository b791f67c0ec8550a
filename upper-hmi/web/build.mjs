// Builds the console into dist/: one bundled, minified app.js and app.css, and index.html.
// Run with `npm run build`; upper-hmi/build.rs runs it when dist/ is older than the sources.
import { build } from 'esbuild';
import { copyFileSync, mkdirSync, readFileSync, rmSync, writeFileSync, renameSync } from 'node:fs';
import { dirname, join } from 'node:path';
import { fileURLToPath } from 'node:url';

const here = dirname(fileURLToPath(import.meta.url));
const out = join(here, 'dist');
// Build beside dist/ and swap it in at the end, so a reader never sees half a build.
const tmp = join(here, `dist.tmp-${process.pid}`);
rmSync(tmp, { recursive: true, force: true });
mkdirSync(tmp, { recursive: true });
try {
  await build({
    entryPoints: [join(here, 'src/main.js')],
    bundle: true,
    minify: true,
    format: 'esm',
    target: ['es2020'],
    outfile: join(tmp, 'app.js'),
    logLevel: 'warning',
    legalComments: 'eof',
  });
  const css = [join(here, 'node_modules/uplot/dist/uPlot.min.css'), join(here, 'style.css')]
    .map((f) => readFileSync(f, 'utf8'))
    .join('\n');
  writeFileSync(join(tmp, 'app.css'), css);
  copyFileSync(join(here, 'index.html'), join(tmp, 'index.html'));
  rmSync(out, { recursive: true, force: true });
  renameSync(tmp, out);
} catch (e) {
  rmSync(tmp, { recursive: true, force: true });
  console.error(`console build failed: ${e.message}`);
  process.exit(1);
}
console.log(`console built into ${out}`);
