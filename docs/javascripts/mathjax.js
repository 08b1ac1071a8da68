// MathJax's settings, read when assets/mathjax/tex-chtml.js loads (mkdocs.yml lists this
// file first). pymdownx.arithmatex (generic mode) wraps each equation in
// <span class="arithmatex">\( ... \)</span> or <div class="arithmatex">\[ ... \]</div>;
// MathJax typesets those and nothing else, so code blocks are never touched.
window.MathJax = {
  tex: {
    inlineMath: [["\\(", "\\)"]],
    displayMath: [["\\[", "\\]"]],
    processEscapes: true,
    processEnvironments: true,
  },
  options: {
    ignoreHtmlClass: ".*|",
    processHtmlClass: "arithmatex",
  },
};

// Material for MkDocs announces each page it shows on document$; typeset it again then.
if (typeof document$ !== "undefined") {
  document$.subscribe(() => {
    if (window.MathJax && MathJax.typesetPromise) {
      MathJax.startup.output.clearCache();
      MathJax.typesetClear();
      MathJax.texReset();
      MathJax.typesetPromise();
    }
  });
}
