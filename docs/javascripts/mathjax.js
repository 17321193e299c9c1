// MathJax 3 for pymdownx.arithmatex (generic mode, \(...\) and \[...\]) and for the $...$ of
// the notebooks' markdown cells; code (pre, code) is skipped, as by default.
window.MathJax = {
  tex: {
    inlineMath: [["\\(", "\\)"], ["$", "$"]],
    displayMath: [["\\[", "\\]"], ["$$", "$$"]],
    processEscapes: true,
    processEnvironments: true,
  },
};

