// The campaign page: poll the data JSON (ETag, ~2 s), redraw cards, charts and tables, run staff forms.
import { el, fmt, postJson } from "./common.js";
import { heatmap, lineChart, svgEl } from "./charts.js";

const POLL_MS = 2000;
const HIDDEN_POLL_MS = 10000;
const main = document.getElementById("main");
const dataUrl = main.dataset.dataUrl;
const placeholder = main.dataset.placeholder;
const live = document.getElementById("live-status");

let etag = null;
let timer = null;
let failures = 0;

const byId = (id) => document.getElementById(id);

function paramName(p) {
  return p.unit ? `${p.name} [${p.unit}]` : p.name;
}

function morphologyText(values) {
  return values.map((v) => fmt(v, 3)).join(" · ");
}

// ----------------------------------------------------------------------------- summary and cards

function renderSummary(data) {
  const c = data.campaign;
  const status = byId("campaign-status");
  status.textContent = c.status;
  status.className = `badge status-${c.status}`;
  byId("stat-wafers").textContent = `${c.wafers_complete} / ${c.wafer_budget}`;
  byId("stat-robots").textContent = `${c.robots_done} of ${c.robots}`;
  byId("stat-trials").textContent = String(c.trials);
  byId("stat-best").textContent = c.best ? `${fmt(c.best.reward)} (robot ${c.best.id})` : "—";
}

function robotRow(robot, trialsPerRobot, bestId) {
  const defective = robot.status === "defective";
  const row = el("tr", {
    class: `robot status-${robot.status}${robot.id === bestId ? " best" : ""}`,
    "data-robot-id": robot.id,
    title: `robot ${robot.id}`,
  });
  row.append(
    el("td", { class: "num" }, String(robot.slot)),
    el("td", { class: "morph" }, morphologyText(robot.morphology)),
    el("td", {}, el("span", { class: `badge status-${robot.status}` }, defective ? "defective ✕" : robot.status.replace("_", " "))),
    el("td", { class: "worker" }, el("span", { title: robot.claimed_by || "" }, robot.claimed_by || (robot.status === "claimed" ? "?" : ""))),
    el(
      "td",
      { class: "num" },
      el("span", { class: "trials" }, `${robot.n_trials}/${trialsPerRobot}`),
      el("progress", { max: trialsPerRobot, value: Math.min(robot.n_trials, trialsPerRobot) }),
    ),
    el("td", { class: "num best-reward" }, defective ? "—" : fmt(robot.best_reward ?? robot.best_reward_any)),
  );
  return row;
}

function waferCard(wafer, data) {
  const c = data.campaign;
  const bestId = c.best ? c.best.id : null;
  const card = el("article", { class: `card wafer status-${wafer.status}`, "data-wafer-id": wafer.id, id: `wafer-${wafer.id}` });
  const defective = wafer.robots.filter((r) => r.status === "defective").length;
  card.append(
    el(
      "header",
      {},
      el("h3", {}, `Wafer ${wafer.index}`),
      el("span", { class: `badge status-${wafer.status}` }, wafer.status),
      defective ? el("span", { class: "badge status-defective" }, `${defective} defective`) : null,
    ),
  );
  const head = el("tr", {});
  for (const name of ["slot", "morphology", "status", "worker", "trials", "best"]) head.append(el("th", {}, name));
  const body = el("tbody", {});
  for (const robot of wafer.robots) body.append(robotRow(robot, c.trials_per_robot, bestId));
  card.append(el("table", { class: "robots" }, el("thead", {}, head), body));
  const foot = el("footer", {});
  if (wafer.notes) foot.append(el("p", { class: "notes" }, wafer.notes));
  foot.append(el("a", { href: wafer.order_sheet_csv, download: true }, "order sheet (CSV)"));
  card.append(foot);
  return card;
}

function renderCards(data) {
  const box = byId("wafer-cards");
  if (!data.wafers.length) {
    box.replaceChildren(el("p", { class: "muted" }, "no wafer yet"));
    return;
  }
  const cards = [...data.wafers].reverse().map((w) => waferCard(w, data));
  box.replaceChildren(...cards);
}

// ----------------------------------------------------------------------------- charts

function renderProgress(data) {
  const p = data.progress;
  const common = { yLabel: "best reward", integerX: true };
  lineChart(byId("chart-cycles"), {
    ...common,
    xLabel: "fabrication cycles",
    series: [{ points: p.cycles, color: "#2563eb", width: 2.2, markers: true, title: "best reward after each wafer" }],
    empty: "no wafer tuned yet",
  });
  lineChart(byId("chart-morphologies"), {
    ...common,
    xLabel: "morphologies evaluated",
    series: [{ points: p.morphologies, color: "#0d9488", width: 2.2, title: "best reward after each tuned robot" }],
    empty: "no robot tuned yet",
  });
  lineChart(byId("chart-experiments"), {
    ...common,
    xLabel: "experiments",
    series: [{ points: p.experiments, color: "#9333ea", width: 2.2, title: "best trial reward so far" }],
    empty: "no experiment yet",
  });
}

function waferColor(index, count) {
  const t = count > 1 ? index / (count - 1) : 0;
  return `hsl(${Math.round(220 - 200 * t)}, 70%, 45%)`;
}

function renderCurves(data) {
  const wafers = data.wafers.map((w) => w.index);
  const count = Math.max(1, wafers.length);
  const newest = wafers.length ? wafers[wafers.length - 1] : null;
  const series = data.curves.map((c) => ({
    points: c.points,
    color: waferColor(c.wafer_index, count),
    width: c.wafer_index === newest ? 2.2 : 1.2,
    opacity: c.wafer_index === newest ? 1 : 0.55,
    title: `robot ${c.robot_id} · wafer ${c.wafer_index} slot ${c.slot} (${c.status})`,
  }));
  lineChart(byId("chart-curves"), { series, xLabel: "trial index", yLabel: "best reward", integerX: true, empty: "no trial yet", xMin: 0 });
  const legend = byId("curves-legend");
  const items = [];
  for (const index of wafers) {
    const swatch = el("span", { class: "swatch" });
    swatch.style.backgroundColor = waferColor(index, count);
    items.push(el("span", { class: "legend-item" }, swatch, `wafer ${index}`));
  }
  legend.replaceChildren(...items);
}

function renderGp(data) {
  const gp = data.gp;
  const note = byId("gp-note");
  const box = byId("gp-slices");
  if (!gp.available) {
    note.textContent = gp.reason || "not available";
    if (!gp.pending) box.replaceChildren();
    return;
  }
  const params = gp.params;
  const stale = gp.fresh === false ? " · updating…" : "";
  note.textContent = `GP fitted on ${gp.n} tuned robots (morphology → best reward); best morphology ${morphologyText(gp.best)} with reward ${fmt(gp.best_reward)}${stale}`;
  if (gp.line) {
    const l = gp.line;
    const svg = svgEl("svg", { class: "chart", viewBox: "0 0 360 240", role: "img", "aria-label": "GP mean" });
    lineChart(svg, {
      xLabel: paramName(params[0]),
      yLabel: "reward",
      series: [
        { points: l.xs.map((x, k) => [x, l.mean[k] + 2 * l.std[k]]), color: "#94a3b8", width: 1, step: false },
        { points: l.xs.map((x, k) => [x, l.mean[k]]), color: "#2563eb", width: 2, step: false },
        { points: l.xs.map((x, k) => [x, l.mean[k] - 2 * l.std[k]]), color: "#94a3b8", width: 1, step: false },
      ],
    });
    box.replaceChildren(el("figure", { class: "chart-box" }, svg, el("figcaption", {}, "posterior mean ± 2σ")));
    return;
  }
  const means = gp.slices.flatMap((s) => s.mean.flat());
  const stds = gp.slices.flatMap((s) => s.std.flat());
  const meanDomain = [Math.min(...means), Math.max(...means)];
  const stdDomain = [0, Math.max(...stds)];
  const figures = [];
  for (const [kind, key, domain, rampName] of [
    ["mean", "mean", meanDomain, "viridis"],
    ["σ", "std", stdDomain, "blues"],
  ]) {
    for (const s of gp.slices) {
      const fixed = Object.entries(s.fixed)
        .map(([k, v]) => `${params[Number(k)].name} = ${fmt(v, 3)}`)
        .join(", ");
      const svg = svgEl("svg", { class: "chart heat", viewBox: "0 0 300 250", role: "img", "aria-label": `GP ${kind}` });
      heatmap(svg, {
        grid: s[key],
        xs: s.xs,
        ys: s.ys,
        xLabel: paramName(params[s.x]),
        yLabel: paramName(params[s.y]),
        domain,
        rampName,
        points: kind === "mean" ? s.points : [],
        best: s.best,
        title: `posterior ${kind}`,
      });
      figures.push(el("figure", { class: "chart-box" }, svg, el("figcaption", {}, fixed ? `${kind} · ${fixed}` : kind)));
    }
  }
  box.replaceChildren(...figures);
}

// ----------------------------------------------------------------------------- best robot, Table I, order sheet

function renderBest(data) {
  const best = data.campaign.best;
  const img = byId("gait-img");
  const caption = byId("best-caption");
  if (!best) {
    caption.textContent = "no robot tuned yet";
    if (img.getAttribute("src") !== placeholder) img.setAttribute("src", placeholder);
    img.setAttribute("alt", "no gait image yet");
    return;
  }
  const url = data.gait && data.gait.url;
  const target = url && url.startsWith("/") ? url : placeholder;
  if (img.getAttribute("src") !== target) img.setAttribute("src", target);
  img.setAttribute("alt", url ? `gait of robot ${best.id}` : `no gait image posted for robot ${best.id}`);
  caption.textContent = `robot ${best.id} · wafer ${best.wafer_index} slot ${best.slot} · reward ${fmt(best.reward)} · morphology ${morphologyText(best.morphology)}${url ? "" : " · no gait image posted yet"}`;
}

function renderCross(data) {
  const box = byId("cross-eval");
  const x = data.cross_evaluation;
  if (!x) {
    box.replaceChildren(
      el("p", { class: "muted" }, "not computed"),
      el("p", { class: "muted small" }, `Post it with PUT /api/v1/campaigns/${data.campaign.id}/cross-evaluation.`),
    );
    return;
  }
  const head = el("tr", {}, el("th", {}, "controller ↓ · morphology →"));
  for (const label of x.labels) head.append(el("th", { class: "num" }, label));
  const body = el("tbody", {});
  x.rewards.forEach((row, i) => {
    const tr = el("tr", {}, el("th", {}, x.labels[i]));
    row.forEach((reward, j) => {
      const pct = x.relative_pct[i][j];
      const cls = i === j ? "num diag" : pct !== null && pct < 0 ? "num worse" : "num better";
      tr.append(el("td", { class: cls, title: `reward ${fmt(reward)}` }, i === j ? fmt(reward) : `${pct === null ? "—" : `${pct > 0 ? "+" : ""}${fmt(pct, 3)} %`}`));
    });
    body.append(tr);
  });
  const foot = [el("p", { class: "muted small" }, `Diagonal: own reward. Off-diagonal: 100·(R(m_j, c_i) − R(m_j, c_j)) / |R(m_j, c_j)|. Recorded by ${x.uploaded_by}.`)];
  if (x.notes) foot.push(el("p", { class: "notes" }, x.notes));
  box.replaceChildren(el("table", { class: "table cross" }, el("thead", {}, head), body), ...foot);
}

function renderOrderSheet(data) {
  const sheet = data.order_sheet;
  const box = byId("order-sheet");
  const title = byId("order-sheet-title");
  if (!sheet) {
    title.textContent = "";
    box.replaceChildren(el("p", { class: "muted" }, "no wafer yet"));
    return;
  }
  title.textContent = `(wafer ${sheet.wafer_index}, ${sheet.status})`;
  const params = data.campaign.morphology_space;
  const head = el("tr", {}, el("th", {}, "slot"), el("th", {}, "robot"), el("th", {}, "status"));
  for (const p of params) head.append(el("th", { class: "num" }, paramName(p)));
  const body = el("tbody", {});
  for (const r of sheet.rows) {
    const tr = el("tr", { class: `status-${r.status}` }, el("td", { class: "num" }, String(r.slot)), el("td", { class: "num" }, String(r.robot_id)), el("td", {}, r.status));
    for (const v of r.morphology) tr.append(el("td", { class: "num" }, fmt(v, 5)));
    body.append(tr);
  }
  box.replaceChildren(
    el("table", { class: "table" }, el("thead", {}, head), body),
    el("p", { class: "buttons" }, el("a", { class: "button", href: sheet.csv_url, download: true }, "Order sheet (CSV)"), el("a", { class: "button", href: sheet.json_url, download: true }, "Order sheet (JSON)")),
  );
}

// ----------------------------------------------------------------------------- staff forms

function renderChoices(data) {
  for (const select of document.querySelectorAll("select[data-choices]")) {
    const kind = select.dataset.choices;
    const previous = select.value;
    const options = [];
    if (kind === "open_wafers") {
      const want = select.dataset.want;
      const wafers = data.choices.open_wafers;
      const sorted = want ? [...wafers.filter((w) => w.status === want), ...wafers.filter((w) => w.status !== want)] : wafers;
      for (const w of sorted) options.push(el("option", { value: w.id }, `wafer ${w.index} (${w.status})`));
      if (!options.length) options.push(el("option", { value: "" }, "no open wafer"));
    } else {
      const robots = [...data.choices.testable_robots].reverse();
      for (const r of robots) options.push(el("option", { value: r.id }, `robot ${r.id} · wafer ${r.wafer_index} slot ${r.slot} (${r.status})`));
      if (!options.length) options.push(el("option", { value: "" }, "no testable robot"));
    }
    select.replaceChildren(...options);
    if ([...select.options].some((o) => o.value === previous)) select.value = previous;
  }
}

const ACTIONS = {
  order: (f) => [`/dashboard/api/wafers/${f.get("wafer_id")}/order`, { notes: f.get("notes") || "" }],
  fabricated: (f) => [`/dashboard/api/wafers/${f.get("wafer_id")}/fabricated`, { defective_slots: f.get("defective_slots") || "", notes: f.get("notes") || "" }],
  "cancel-wafer": (f) => [`/dashboard/api/wafers/${f.get("wafer_id")}/cancel`, { reason: f.get("reason") || "" }],
  "cancel-campaign": (f, form) => [`/dashboard/api/campaigns/${form.dataset.campaignId}/cancel`, { confirm: f.get("confirm") === "on" }],
  trial: (f) => [
    `/dashboard/api/robots/${f.get("robot_id")}/trials`,
    {
      reward: f.get("reward") || "",
      controller: f.get("controller") || "",
      phase: f.get("phase") || "bo",
      operator: f.get("operator") || "",
      station: f.get("station") || "",
      notes: f.get("notes") || "",
    },
  ],
};

function setUpForms() {
  for (const form of document.querySelectorAll("form.action")) {
    form.addEventListener("submit", async (event) => {
      event.preventDefault();
      const message = form.querySelector(".message");
      const fields = new FormData(form);
      const select = form.querySelector("select[data-choices]");
      message.className = "message";
      if (select && !select.value) {
        message.textContent = select.dataset.choices === "open_wafers" ? "There is no open wafer to act on." : "There is no robot to enter a trial for.";
        message.classList.add("error");
        return;
      }
      const [url, body] = ACTIONS[form.dataset.action](fields, form);
      const button = form.querySelector("button[type=submit]");
      button.disabled = true;
      message.textContent = "working…";
      try {
        const answer = await postJson(url, body);
        message.textContent = answer.message;
        message.classList.add("ok");
        form.querySelectorAll("textarea, input[type=text]").forEach((input) => {
          input.value = "";
        });
        refreshNow();
      } catch (error) {
        message.textContent = error.status === 401 ? "Your session ended; sign in again." : error.message;
        message.classList.add("error");
      } finally {
        button.disabled = false;
      }
    });
  }
}

// ----------------------------------------------------------------------------- polling

function render(data) {
  const steps = [renderSummary, renderCards, renderProgress, renderGp, renderCurves, renderBest, renderCross, renderOrderSheet, renderChoices];
  for (const step of steps) {
    try {
      step(data);
    } catch (error) {
      console.error(`dashboard: ${step.name} failed`, error);
    }
  }
  main.dataset.version = data.version;
}

function schedule(ms) {
  clearTimeout(timer);
  timer = setTimeout(poll, ms);
}

function refreshNow() {
  schedule(0);
}

async function poll() {
  const headers = etag ? { "If-None-Match": etag } : {};
  try {
    const response = await fetch(dataUrl, { headers, credentials: "same-origin", cache: "no-store" });
    if (response.status === 401) {
      live.replaceChildren("Signed out. ", el("a", { href: `/dashboard/login?next=${encodeURIComponent(window.location.pathname)}` }, "Sign in again"));
      live.className = "live error";
      return;
    }
    if (response.status === 200) {
      etag = response.headers.get("ETag");
      render(await response.json());
    } else if (response.status !== 304) {
      throw new Error(`HTTP ${response.status}`);
    }
    failures = 0;
    live.className = "live ok";
    live.textContent = `live · updated ${new Date().toLocaleTimeString()}`;
  } catch (error) {
    failures += 1;
    live.className = "live error";
    live.textContent = `connection lost (${error.message}); retrying…`;
  }
  const base = document.hidden ? HIDDEN_POLL_MS : POLL_MS;
  schedule(Math.min(30000, base * 2 ** Math.min(failures, 4)));
}

document.addEventListener("visibilitychange", () => {
  if (!document.hidden) refreshNow();
});
setUpForms();
poll();
