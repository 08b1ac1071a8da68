// Typeset every equation of the built site with the MathJax the site serves, as the
// browser would (input/tex with its autoloaded extensions), and report the ones that fail:
// a TeX syntax error, or a macro MathJax does not know (shown in red in the page).
//   node tests/mathjax_check.js MATHJAX_ES5_DIR < equations.json
// equations.json: [[where, tex, display], ...]. Exit status 1 if any equation fails.
const root = process.argv[2];
const equations = JSON.parse(require("fs").readFileSync(0, "utf8"));
global.MathJax = {
  loader: {paths: {mathjax: root}, load: ["input/tex", "adaptors/liteDOM"], require: require},
  tex: {formatError: (jax, err) => { throw err; }},
  startup: {typeset: false},
};
require(root + "/startup.js");
MathJax.startup.promise.then(async () => {
  let bad = 0;
  for (const [where, tex, display] of equations) {
    let problem = null;
    try {
      const mml = await MathJax.tex2mmlPromise(tex, {display});
      if (mml.includes('mathcolor="red"')) problem = "undefined macro";
    } catch (err) {
      problem = err.message;
    }
    if (problem) {
      bad++;
      console.log(`${where}: ${problem}: ${tex.slice(0, 100)}`);
    }
  }
  console.log(`${equations.length} equations, ${bad} failed`);
  process.exit(bad ? 1 : 0);
}).catch((err) => { console.log(`MathJax did not start: ${err}`); process.exit(2); });
