// The page of `omnieqa serve`: plain fetch calls to the same routes a robot uses (the token, when the server
// has one, travels in the cookie that opening the page with ?token=... sets).
"use strict";

const $ = (id) => document.getElementById(id);
let current = null;
let info = null;

async function call(path, options = {}) {
  const response = await fetch(path, { credentials: "same-origin", ...options });
  const body = await response.json().catch(() => ({}));
  if (!response.ok) {
    const detail = body.error || (body.detail && JSON.stringify(body.detail)) || response.statusText;
    throw new Error(`${response.status}: ${detail}`);
  }
  return body;
}

function showError(message) {
  $("error").hidden = !message;
  $("error").textContent = message || "";
}

async function loadInfo() {
  info = await call("/info");
  $("info").textContent = `model ${info.model} · method ${info.method} · answerer ${info.answerer || "none"}`;
  $("method").replaceChildren(...info.methods.map((m) => new Option(m, m, m === info.method, m === info.method)));
  $("ask-button").disabled = !info.answerer;
  $("ask-button").title = info.answerer ? "" : "the server was started without --answerer";
}

async function refreshEpisodes() {
  const episodes = await call("/episodes");
  const select = $("episode");
  const ids = episodes.map((e) => e.id);
  if (ids.join() !== [...select.options].map((o) => o.value).join()) {
    select.replaceChildren(...ids.map((id) => new Option(id, id)));
  }
  if (!current || !ids.includes(current)) current = ids[0] || null;
  select.value = current || "";
  const episode = episodes.find((e) => e.id === current);
  if (episode) showEpisode(episode);
}

function showEpisode(e) {
  const size = e.frame_size ? `${e.frame_size[0]}x${e.frame_size[1]} ${e.kind}` : "";
  $("status").textContent = `${e.frames_stored} frames stored, ${e.frames_encoded} encoded` +
    (e.pending ? `, ${e.pending} waiting` : "") + ` · ${size} · memory ${(e.memory_bytes / 1e6).toFixed(1)} MB` +
    (e.error ? ` · error: ${e.error}` : "");
  const strip = $("frames");
  const first = Math.max(0, e.frames_stored - 12);
  const wanted = [];
  for (let i = e.frames_stored - 1; i >= first; i--) wanted.push(i);
  if (strip.dataset.key !== `${e.id}:${wanted.join()}:${e.frames_encoded}`) {
    strip.dataset.key = `${e.id}:${wanted.join()}:${e.frames_encoded}`;
    strip.replaceChildren(...wanted.map((i) => {
      const figure = document.createElement("figure");
      figure.className = i < e.frames_encoded ? "encoded" : "pending";
      const img = new Image();
      img.src = `/episodes/${encodeURIComponent(e.id)}/frames/${i}.jpg?width=240`;
      img.alt = `frame ${i}`;
      const caption = document.createElement("figcaption");
      caption.textContent = `frame ${i}` + (i < e.frames_encoded ? "" : " (encoding)");
      figure.append(img, caption);
      return figure;
    }));
  }
}

function fmt(value) {
  return value === null || value === undefined ? "-" : value.toFixed(4);
}

function showResult(result) {
  $("answer").hidden = !("answer" in result);
  $("answer").textContent = result.answer ? `${result.answer}  (${result.answerer})` : "";
  $("used").textContent = `${result.method}, K=${result.k}: chosen from the ${result.frames} frames encoded ` +
    `when the question arrived` + (result.fallback ? ` · fallback: ${result.fallback}` : "");
  $("views").replaceChildren(...result.selected.map((row, i) => {
    const card = document.createElement("div");
    card.className = "card";
    card.innerHTML = `<div class="rank">${i + 1}</div><img class="view" alt="view ${row.view}">` +
      `<div class="meta"><b></b><br>score ${fmt(row.score)} · probability ${fmt(row.probability)}</div>` +
      `<img class="where" alt="where ${row.view} looks in its 360-degree frame">`;
    card.querySelector(".view").src = row.image;
    card.querySelector(".where").src = row.where;
    card.querySelector("b").textContent = row.view;
    return card;
  }));
}

$("episode").addEventListener("change", (event) => {
  current = event.target.value;
  refreshEpisodes().catch((e) => showError(e.message));
});

$("open-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  try {
    const episode = await call("/episodes/open", {
      method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ path: $("open-path").value }),
    });
    current = episode.id;
    showError("");
    await refreshEpisodes();
  } catch (e) {
    showError(e.message);
  }
});

$("ask-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  if (!current) return showError("no episode selected");
  const route = event.submitter ? event.submitter.dataset.route : "select";
  const buttons = [$("select-button"), $("ask-button")];
  const enabled = buttons.map((b) => !b.disabled);
  buttons.forEach((b) => { b.disabled = true; });
  try {
    const result = await call(`/episodes/${encodeURIComponent(current)}/${route}`, {
      method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ question: $("question").value, method: $("method").value,
                             k: parseInt($("k").value, 10) }),
    });
    showError("");
    showResult(result);
  } catch (e) {
    showError(e.message);
  } finally {
    buttons.forEach((b, i) => { b.disabled = !enabled[i]; });
  }
});

loadInfo().then(refreshEpisodes).catch((e) => showError(e.message));
setInterval(() => refreshEpisodes().catch((e) => showError(e.message)), 1000);
