// racelog ui: training curves as Plotly plots (hover, zoom, legend toggles, smoothing, log y)
// from /api/curves, and a running run's page kept up to date.
"use strict";

const LABELS = {
  goal_rate_100: "goal rate (last 100 episodes)", mean_return_100: "return (last 100 episodes)",
  epsilon: "epsilon", loss: "loss", td_error: "TD error", q_mean: "Q",
};

function smooth(values, weight) {  // TensorBoard's exponential moving average, debiased
  const out = [];
  let last = 0, n = 0;
  for (const v of values) {
    last = last * weight + (1 - weight) * v;
    n += 1;
    out.push(last / (1 - Math.pow(weight, n)));
  }
  return out;
}

function racelogCurves() {
  const box = document.getElementById("curves");
  if (!box) return;
  const runs = JSON.parse(box.dataset.runs);
  const slider = document.getElementById("smoothing");
  const logy = document.getElementById("logy");
  let data = null;
  function draw() {
    const weight = parseFloat(slider.value);
    document.getElementById("smoothing-value").textContent = weight.toFixed(2);
    for (const [metric, series] of Object.entries(data)) {
      let div = document.getElementById("plot-" + metric);
      if (!div) {
        div = document.createElement("div");
        div.id = "plot-" + metric;
        div.className = "plot";
        div.dataset.metric = metric;
        box.appendChild(div);
      }
      const traces = [];
      for (const [name, s] of Object.entries(series)) {
        traces.push({x: s.index, y: weight > 0 ? smooth(s.value, weight) : s.value, name: name,
          mode: "lines", hovertemplate: "%{x:,}: %{y:.4g}<extra>" + name + "</extra>"});
      }
      Plotly.react(div, traces, {
        title: {text: LABELS[metric] || metric, font: {size: 13}},
        margin: {l: 50, r: 10, t: 30, b: 35}, showlegend: true,
        legend: {orientation: "h", y: -0.2}, xaxis: {title: {text: "episode / step"}},
        yaxis: {type: logy.checked ? "log" : "linear", autorange: true},
      }, {responsive: true, displaylogo: false});
    }
  }
  function load() {
    const q = runs.map(r => "run=" + encodeURIComponent(r)).join("&");
    return fetch("/api/curves?" + q).then(r => r.json()).then(got => {
      data = got;
      box.dataset.curves = Object.keys(got).length;
      draw();
    });
  }
  slider.addEventListener("input", draw);
  logy.addEventListener("change", draw);
  window.racelogReloadCurves = load;
  return load();
}

function racelogFollow(runId) {  // a running run: counts and curves without a reload
  const tick = () => fetch("/api/run/" + encodeURIComponent(runId) + "/status")
    .then(r => r.json()).then(s => {
      document.getElementById("run-status").textContent = s.status;
      document.getElementById("train-episodes").textContent = s.train_episodes.toLocaleString("en");
      document.getElementById("eval-episodes").textContent = s.eval_episodes.toLocaleString("en");
      if (window.racelogReloadCurves) window.racelogReloadCurves().catch(() => {});
      if (s.status === "running") setTimeout(tick, 2000);
    }, () => {  // the server stopped or restarts: say so and keep asking
      document.getElementById("run-status").textContent = "server unreachable, retrying";
      setTimeout(tick, 5000);
    });
  setTimeout(tick, 2000);
}
