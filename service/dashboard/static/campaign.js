// The campaign page: poll the data JSON (ETag, ~2 s), redraw cards, charts and tables, run staff forms.
import { el, fmt, postJson } from "./common.js";
import { heatmap, lineChart, svgEl } from "./charts.js";

const POLL_MS = 2000;
const HIDDEN_POLL_MS = 10000;
const main = document.getElementById("main");
const dataUrl = main.dataset.dataUrl;
const placeholder = main.dataset.placeholder;
const live = document.getElementById("live-status");
const campaignId = main.dataset.campaignId;
const canAct = main.dataset.canAct === "1";
let rewardUnit = "m";
let latestData = null;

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

/** A reward for people, with its unit ("0.4123 m"). */
function reward(value) {
  return value === null || value === undefined ? "—" : `${fmt(value)} ${rewardUnit}`;
}

/** A reward axis title with its unit. */
function rewardAxis(name) {
  return `${name} [${rewardUnit}]`;
}

// ----------------------------------------------------------------------------- summary and cards

function renderSummary(data) {
  const c = data.campaign;
  const status = byId("campaign-status");
  status.textContent = c.status;
  status.className = `badge status-${c.status}`;
  byId("stat-wafers").textContent = `${c.wafers_complete} / ${c.wafer_budget}`;
  const rc = c.robot_counts;
  byId("stat-robots").textContent = `${rc.tuned} of ${rc.tunable}`;
  const notes = [];
  if (rc.defective) notes.push(`${rc.defective} defective`);
  if (rc.broken) notes.push(`${rc.broken} broken`);
  if (rc.needs_attention) notes.push(`${rc.needs_attention} need attention`);
  if (rc.awaiting_fabrication) notes.push(`${rc.awaiting_fabrication} awaiting fabrication`);
  byId("stat-robots-note").textContent = notes.join(" · ");
  byId("stat-trials").textContent = String(c.trials);
  byId("stat-best").textContent = c.best ? `${reward(c.best.reward)} (robot ${c.best.wafer_index}·${c.best.slot}${c.mixed_fidelity && c.best.fidelity ? `, ${c.best.fidelity}` : ""})` : "—";
  renderCorrelation(data.correlation);
}

// A mixed-fidelity campaign's learned correlation of simulated and physical rewards (or why not yet).
function renderCorrelation(corr) {
  const value = document.getElementById("stat-correlation");
  if (!value || !corr) return;
  const note = byId("stat-correlation-note");
  if (!corr.available) {
    value.textContent = corr.pending ? "fitting…" : "not enough data";
    note.textContent = corr.reason || "";
    return;
  }
  value.textContent = `ρ = ${corr.rho.toFixed(2)}`;
  note.textContent = `from ${corr.n_simulated} simulated and ${corr.n_physical} physical trials${corr.fresh === false ? " · updating…" : ""}`;
}

function robotRow(robot, trialsPerRobot, bestId, fidelity = {}) {
  const defective = robot.status === "defective";
  const row = el("tr", {
    class: `robot status-${robot.status}${robot.id === bestId ? " best" : ""}`,
    "data-robot-id": robot.id,
    title: `robot ${robot.label}`,
  });
  const status = el("td", {}, el("span", { class: `badge status-${robot.status}` }, defective ? "defective ✕" : robot.status.replace("_", " ")));
  if (robot.failures) status.append(el("span", { class: "failures", title: "failed evaluations (driver errors, timeouts, operator 'broken')" }, ` ⚠ ${robot.failures} failed`));
  row.append(
    el("td", { class: "num" }, String(robot.slot)),
    el("td", { class: "morph" }, morphologyText(robot.morphology)),
    status,
    el("td", { class: "worker" }, el("span", { title: robot.claimed_by || "" }, robot.claimed_by || (robot.status === "claimed" ? "?" : ""))),
    trialsCell(robot, trialsPerRobot),
    el("td", { class: "num best-reward" }, defective ? "—" : fmt(robot.best_reward ?? robot.best_reward_any), simBadge(robot, fidelity)),
  );
  return row;
}

// The trials of a robot against its budget; with a sim pass, its physical trials against the stand's
// budget and its sim pass's progress beside them (the two fidelities apart).
function trialsCell(robot, trialsPerRobot) {
  const pass = robot.sim_pass;
  const n = pass ? robot.n_physical : robot.n_trials;
  const cell = el(
    "td",
    { class: "num" },
    el("span", { class: "trials", title: pass ? "physical trials on the stand" : "trials" }, `${n}/${trialsPerRobot}`),
    el("progress", { max: trialsPerRobot, value: Math.min(n, trialsPerRobot) }),
  );
  if (pass) {
    const state = pass.done >= pass.budget ? "done" : "running";
    cell.append(
      el(
        "span",
        { class: `badge fidelity-sim sim-pass sim-pass-${state}`, title: `sim pass: ${pass.done} of ${pass.budget} simulated trials before the stand` },
        `sim pass ${pass.done}/${pass.budget}`,
      ),
    );
  }
  return cell;
}

// A mixed-fidelity campaign's robot with simulated trials: how many, and whether they count.
function simBadge(robot, fidelity) {
  if (!fidelity.mixed || !robot.n_simulated || robot.sim_pass) return null;
  const counted = fidelity.results === "physical" ? "not counted toward the best (physical results only)" : "counted toward the best";
  return el("span", { class: "badge fidelity-sim", title: `${robot.n_simulated} simulated trials, ${counted}` }, `sim ${robot.n_simulated}`);
}

function waferCard(wafer, data) {
  const c = data.campaign;
  const bestId = c.best ? c.best.id : null;
  const fidelity = { mixed: c.mixed_fidelity, results: c.results_fidelity };
  const card = el("article", { class: `card wafer status-${wafer.status}`, "data-wafer-index": wafer.index, id: `wafer-${wafer.index}` });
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
  for (const name of ["slot", "morphology", "status", "worker", "trials", `best [${rewardUnit}]`]) head.append(el("th", {}, name));
  const body = el("tbody", {});
  for (const robot of wafer.robots) body.append(robotRow(robot, c.trials_per_robot, bestId, fidelity));
  card.append(el("div", { class: "scroll-x" }, el("table", { class: "robots" }, el("thead", {}, head), body)));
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
  const common = { yLabel: rewardAxis("best reward"), integerX: true };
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
    title: `robot ${c.wafer_index}·${c.slot} · wafer ${c.wafer_index} slot ${c.slot} (${c.status})`,
  }));
  lineChart(byId("chart-curves"), { series, xLabel: "trial index", yLabel: rewardAxis("best reward"), integerX: true, empty: "no trial yet", xMin: 0 });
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
  note.textContent = `GP fitted on ${gp.n} tuned robots (morphology → best reward); best morphology ${morphologyText(gp.best)} with reward ${reward(gp.best_reward)}${stale}`;
  if (gp.line) {
    const l = gp.line;
    const svg = svgEl("svg", { class: "chart", viewBox: "0 0 360 240", role: "img", "aria-label": "GP mean" });
    lineChart(svg, {
      xLabel: paramName(params[0]),
      yLabel: rewardAxis("reward"),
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
        title: `posterior ${kind} [${rewardUnit}]`,
        unit: rewardUnit,
      });
      figures.push(el("figure", { class: "chart-box" }, svg, el("figcaption", {}, fixed ? `${kind} · ${fixed}` : kind)));
    }
  }
  box.replaceChildren(...figures);
}

// ----------------------------------------------------------------------------- best robot, Table I, order sheet

function paramTable(title, rows) {
  const body = el("tbody", {});
  for (const r of rows) body.append(el("tr", {}, el("th", {}, r.name), el("td", { class: "num" }, fmt(r.value, 5)), el("td", { class: "unit" }, r.unit || "—")));
  return el("table", { class: "table params" }, el("caption", {}, title), el("thead", {}, el("tr", {}, el("th", {}, "parameter"), el("th", { class: "num" }, "value"), el("th", {}, "unit"))), body);
}

function renderBest(data) {
  const best = data.campaign.best;
  const img = byId("gait-img");
  const caption = byId("best-caption");
  const params = byId("best-params");
  if (!best) {
    caption.textContent = "no robot tuned yet";
    if (img.getAttribute("src") !== placeholder) img.setAttribute("src", placeholder);
    img.setAttribute("alt", "no gait image yet");
    params.replaceChildren();
    return;
  }
  const label = `${best.wafer_index}·${best.slot}`;
  const url = data.gait && data.gait.url;
  const target = url && url.startsWith("/") ? url : placeholder;
  if (img.getAttribute("src") !== target) img.setAttribute("src", target);
  img.setAttribute("alt", url ? `gait of robot ${label}` : `no gait image posted for robot ${label}`);
  caption.textContent = `robot ${label} · wafer ${best.wafer_index}, slot ${best.slot} · reward ${reward(best.reward)}${url ? "" : " · no gait image posted yet"}`;
  const morphology = data.campaign.morphology_space.map((p, k) => ({ name: p.name, value: best.morphology[k], unit: p.unit }));
  const tables = [paramTable("morphology", morphology)];
  if (best.controller && best.controller.length) tables.push(paramTable("controller (its best trial)", best.controller));
  else tables.push(el("p", { class: "muted small" }, "the best trial's controller is not stored"));
  params.replaceChildren(...tables);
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
  box.replaceChildren(el("div", { class: "scroll-x" }, el("table", { class: "table cross" }, el("thead", {}, head), body)), ...foot);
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
    const tr = el("tr", { class: `status-${r.status}` }, el("td", { class: "num" }, String(r.slot)), el("td", {}, r.label), el("td", {}, r.status.replace("_", " ")));
    for (const v of r.morphology) tr.append(el("td", { class: "num" }, fmt(v, 5)));
    body.append(tr);
  }
  box.replaceChildren(
    el("div", { class: "scroll-x" }, el("table", { class: "table" }, el("thead", {}, head), body)),
    el("p", { class: "buttons" }, el("a", { class: "button", href: sheet.csv_url, download: true }, "Order sheet (CSV)"), el("a", { class: "button", href: sheet.json_url, download: true }, "Order sheet (JSON)"), el("a", { class: "button", href: sheet.html_url, target: "_blank" }, "Printable order sheet")),
  );
}

// ----------------------------------------------------------------------------- the to-do strip

function todoForm(item) {
  const action = { order: "order", fabricate: "fabricated", attend: "attend" }[item.kind];
  const form = el("form", { class: "form action todo-form", "data-action": action, novalidate: true });
  const target = item.kind === "attend" ? `${item.wafer_index}:${item.slot}` : String(item.wafer_index);
  form.append(el("input", { type: "hidden", name: "target", value: target }));
  if (item.kind === "order") {
    form.append(el("label", {}, "PO", el("input", { name: "po", type: "text", maxlength: 64, placeholder: "e.g. PO-4711" })));
    form.append(el("label", {}, "Notes", el("input", { name: "notes", type: "text", maxlength: 4000, placeholder: "fab run…" })));
    form.append(el("button", { type: "submit", class: "primary" }, `Place the order for wafer ${item.wafer_index}`));
  } else if (item.kind === "fabricate") {
    form.append(el("label", {}, "Defective slots", el("input", { name: "defective_slots", type: "text", maxlength: 2000, placeholder: "e.g. 3 (blank: all good)" })));
    form.append(el("label", {}, "Notes", el("input", { name: "notes", type: "text", maxlength: 4000 })));
    form.append(confirmBox());
    form.append(el("button", { type: "submit", class: "primary" }, `Record fabrication of wafer ${item.wafer_index}`));
  } else {
    form.append(el("label", {}, "Reason", el("input", { name: "reason", type: "text", maxlength: 4000, placeholder: "what was found, what was done" })));
    const buttons = el("div", { class: "buttons" });
    if (item.can_return) buttons.append(el("button", { type: "submit", class: "primary", name: "do", value: "return" }, "Return to service"));
    buttons.append(el("button", { type: "submit", class: "danger", name: "do", value: "broken" }, "Mark broken"));
    form.append(buttons);
  }
  form.append(el("p", { class: "message", role: "status", "aria-live": "polite" }));
  return form;
}

function confirmBox() {
  const box = el("div", { class: "confirm", hidden: true });
  box.append(el("label", { class: "check" }, el("input", { type: "checkbox", name: "confirm" }), " ", el("span", { class: "confirm-text" })));
  return box;
}

function todoItem(item) {
  const li = el("li", { class: `todo-item kind-${item.kind}`, "data-key": item.key });
  const text = el("div", { class: "todo-text" }, el("h3", { class: "todo-title" }, item.title), el("p", { class: "todo-detail" }, item.detail));
  li.append(text);
  if (item.kind === "order") {
    const sheet = latestData.wafers.find((w) => w.index === item.wafer_index);
    if (sheet) text.append(el("p", { class: "small" }, "Order sheet: ", el("a", { href: sheet.order_sheet_html, target: "_blank" }, "printable"), " · ", el("a", { href: sheet.order_sheet_csv, download: true }, "CSV"), " · ", el("a", { href: sheet.order_sheet_json, download: true }, "JSON")));
  }
  if (canAct) li.append(todoForm(item));
  return li;
}

function renderTodo(data) {
  latestData = data;
  const list = byId("todo-items");
  const idle = byId("todo-idle");
  const items = data.todo.items;
  idle.textContent = data.todo.idle || "";
  idle.hidden = !data.todo.idle;
  byId("todo").classList.toggle("has-items", items.length > 0);
  const existing = new Map([...list.children].map((li) => [li.dataset.key, li]));
  const nodes = items.map((item) => {
    const li = existing.get(item.key);
    if (!li) return todoItem(item);
    li.querySelector(".todo-title").textContent = item.title;
    li.querySelector(".todo-detail").textContent = item.detail;
    return li;
  });
  const same = nodes.length === list.children.length && nodes.every((n, k) => list.children[k] === n);
  if (!same) list.replaceChildren(...nodes);
}

// ----------------------------------------------------------------------------- staff forms

const EMPTY = {
  order: "no proposed wafer",
  fabricate: "no ordered wafer",
  amend: "no wafer whose record can be corrected",
  cancel: "no open wafer",
  return: "no robot needs attention",
  broken: "no robot under test",
  trial: "no testable robot",
};

function renderChoices(data) {
  for (const select of document.querySelectorAll("select[data-choices]")) {
    const kind = select.dataset.choices;
    const previous = select.value;
    const list = data.choices[kind] || [];
    const options = list.map((c) => el("option", { value: c.value ?? String(c.index) }, c.label));
    if (!options.length) options.push(el("option", { value: "" }, EMPTY[kind] || "nothing to act on"));
    select.replaceChildren(...options);
    if ([...select.options].some((o) => o.value === previous)) select.value = previous;
    const form = select.closest("form");
    form.classList.toggle("empty", !list.length);
    form.querySelector("button[type=submit]").disabled = !list.length;
  }
  const note = byId("trial-note");
  if (note) {
    const finished = data.campaign.status !== "active";
    note.hidden = !finished;
    note.textContent = finished ? `The campaign is ${data.campaign.status}: a trial entered now can change its result (best robot).` : "";
  }
}

function wafer(f) {
  return `/dashboard/api/campaigns/${campaignId}/wafers/${encodeURIComponent(f.get("target"))}`;
}

function robot(f) {
  const [index, slot] = String(f.get("target")).split(":");
  return `/dashboard/api/campaigns/${campaignId}/wafers/${encodeURIComponent(index)}/robots/${encodeURIComponent(slot)}`;
}

const text = (f, name) => f.get(name) || "";
const confirmed = (f) => f.get("confirm") === "on";

const ACTIONS = {
  order: (f) => [`${wafer(f)}/order`, { notes: text(f, "notes") }],
  fabricated: (f) => [`${wafer(f)}/fabricated`, { defective_slots: text(f, "defective_slots"), notes: text(f, "notes"), confirm: confirmed(f) }],
  amend: (f) => [`${wafer(f)}/fabrication`, { defective_slots: text(f, "defective_slots"), reason: text(f, "reason"), confirm: confirmed(f) }],
  "cancel-wafer": (f) => [`${wafer(f)}/cancel`, { reason: text(f, "reason"), confirm: confirmed(f) }],
  return: (f) => [`${robot(f)}/return`, { reason: text(f, "reason") }],
  broken: (f) => [`${robot(f)}/broken`, { reason: text(f, "reason") }],
  "cancel-campaign": (f, form) => [`/dashboard/api/campaigns/${form.dataset.campaignId}/cancel`, { confirm: confirmed(f) }],
  trial: (f) => [
    `${robot(f)}/trials`,
    {
      reward: text(f, "reward"),
      controller: text(f, "controller"),
      phase: f.get("phase") || "bo",
      operator: text(f, "operator"),
      station: text(f, "station"),
      notes: text(f, "notes"),
    },
  ],
};

function resetConfirm(form) {
  const box = form.querySelector(".confirm");
  if (!box) return;
  box.hidden = true;
  box.querySelector("input[type=checkbox]").checked = false;
}

async function submitAction(form, submitter) {
  const message = form.querySelector(".message");
  const fields = new FormData(form);
  message.className = "message";
  if (!fields.get("target") && form.dataset.action !== "cancel-campaign") {
    message.textContent = "There is nothing here this action applies to.";
    message.classList.add("error");
    return;
  }
  const action = form.dataset.action === "attend" ? submitter && submitter.value : form.dataset.action;
  const [url, body] = ACTIONS[action](fields, form);
  const buttons = [...form.querySelectorAll("button[type=submit]")];
  buttons.forEach((b) => {
    b.disabled = true;
  });
  message.textContent = "working…";
  try {
    const answer = await postJson(url, body);
    message.textContent = answer.message;
    message.classList.add("ok");
    form.querySelectorAll("textarea, input[type=text]").forEach((input) => {
      input.value = "";
    });
    resetConfirm(form);
    if (form.classList.contains("todo-form")) {
      const strip = byId("todo-message");
      strip.textContent = answer.message;
      strip.className = "message ok";
    }
    refreshNow();
  } catch (error) {
    const box = form.querySelector(".confirm");
    if (error.code === "confirm_required" && box) {
      box.querySelector(".confirm-text").textContent = error.message;
      box.hidden = false;
      message.textContent = "Confirm above, then submit again.";
    } else {
      message.textContent = error.status === 401 ? "Your session ended; sign in again." : error.message;
    }
    message.classList.add("error");
  } finally {
    buttons.forEach((b) => {
      b.disabled = false;
    });
  }
}

function setUpForms() {
  document.addEventListener("submit", (event) => {
    const form = event.target;
    if (!(form instanceof HTMLFormElement) || !form.classList.contains("action")) return;
    event.preventDefault();
    submitAction(form, event.submitter);
  });
  document.addEventListener("change", (event) => {
    const form = event.target.closest && event.target.closest("form.action");
    if (form && event.target.name !== "confirm") resetConfirm(form);
  });
}

// ----------------------------------------------------------------------------- polling

function render(data) {
  rewardUnit = data.campaign.reward_unit || "m";
  const steps = [renderSummary, renderTodo, renderCards, renderProgress, renderGp, renderCurves, renderBest, renderCross, renderOrderSheet, renderChoices];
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
