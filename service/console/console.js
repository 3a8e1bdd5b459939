// ActiveFace operator console: plain JavaScript over the public API, the same routes and keys as any client.
// The API key lives in sessionStorage only (gone when the tab closes). Every value from the API is put into
// the page with textContent, never as HTML.
"use strict";

const ROOT = new URL("..", window.location.href); // the service root, also behind a path prefix
const KEY_STORAGE = "activeface.apiKey";
const $ = (selector) => document.querySelector(selector);

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (name === "class") node.className = value;
    else if (name.startsWith("on")) node.addEventListener(name.slice(2), value);
    else node.setAttribute(name, value);
  }
  for (const child of children) node.append(child instanceof Node ? child : String(child));
  return node;
}

// ---- API ------------------------------------------------------------------------------------------------
class ApiError extends Error {
  constructor(status, body) {
    const error = (body && body.error) || {};
    super(`${status} ${error.code || "error"}: ${error.message || "request failed"}`);
    this.status = status;
    this.code = error.code;
    this.detail = error.detail || {};
  }
}

function headers() {
  const key = sessionStorage.getItem(KEY_STORAGE);
  return key ? { "X-API-Key": key } : {};
}

async function api(method, path, { json, form, raw } = {}) {
  const init = { method, headers: headers() };
  if (json !== undefined) {
    init.body = JSON.stringify(json);
    init.headers["Content-Type"] = "application/json";
  } else if (form !== undefined) {
    init.body = form;
  }
  const response = await fetch(new URL(path, ROOT), init);
  if (!response.ok) {
    let body = null;
    try { body = await response.json(); } catch (_) { /* not JSON */ }
    throw new ApiError(response.status, body);
  }
  if (raw) return response;
  return response.status === 204 ? null : response.json();
}

function imageForm(blob, filename, fields = {}) {
  const form = new FormData();
  form.append("image", blob, filename);
  for (const [name, value] of Object.entries(fields)) {
    if (value !== undefined && value !== null && value !== "") form.append(name, String(value));
  }
  return form;
}

function say(text, kind = "info") {
  const box = $("#message");
  box.textContent = text;
  box.className = kind;
  box.hidden = !text;
}

// Runs a user action; its errors are shown. A refresh (clear = false) keeps the last message visible.
async function guarded(action, clear = true) {
  try {
    if (clear) say("");
    return await action();
  } catch (error) {
    say(error.message, "error");
    return undefined;
  }
}

// ---- key ------------------------------------------------------------------------------------------------
function showKeyState() {
  $("#key-state").textContent = sessionStorage.getItem(KEY_STORAGE) ? "key set for this tab" : "no key";
}

$("#key-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const key = $("#api-key").value.trim();
  if (key) sessionStorage.setItem(KEY_STORAGE, key);
  else sessionStorage.removeItem(KEY_STORAGE);
  $("#api-key").value = "";
  showKeyState();
  route();
});

// ---- pages ----------------------------------------------------------------------------------------------
const pages = {
  persons: loadPersons, recognize: () => {}, sessions: startLive, corrections: loadCorrections, evaluation: loadPlots,
};

function route() {
  const name = (window.location.hash || "#persons").slice(1);
  const page = name in pages ? name : "persons";
  if (page !== "sessions") stopLive();
  for (const section of document.querySelectorAll(".page")) section.hidden = section.id !== `page-${page}`;
  for (const link of document.querySelectorAll("nav a[data-page]")) {
    link.classList.toggle("active", link.dataset.page === page);
  }
  pages[page]();
}
window.addEventListener("hashchange", route);

// ---- persons --------------------------------------------------------------------------------------------
// A gallery can hold thousands of persons. The console shows one page of them (searched on the server,
// after the typing pauses), loads a card's samples and thumbnails only once the card scrolls into view, and
// sends at most MAX_PARALLEL of those requests at once: opening the page or typing a search costs a few
// requests, not one per person and photo (which a rate-limited service answers with 429).
const PAGE_SIZE = 24;
const MAX_PARALLEL = 4;
const SEARCH_DELAY_MS = 300;
const thumbnails = new Map(); // face id -> object URL (faces never change content)
let personOffset = 0;
let personQuery = ""; // the search the list shows (the box may hold newer typing, applied once it pauses)
let personsShown = 0; // bumped by every load, so a slower earlier answer never replaces a newer one

let running = 0;
const waiting = [];
// Runs `task` when fewer than MAX_PARALLEL limited tasks are running; a finishing task hands its slot on.
async function limited(task) {
  if (running < MAX_PARALLEL) running += 1;
  else await new Promise((resolve) => waiting.push(resolve));
  try {
    return await task();
  } finally {
    const next = waiting.shift();
    if (next) next();
    else running -= 1;
  }
}

async function thumbnail(personId, face) {
  if (!thumbnails.has(face.id)) {
    const response = await limited(() => api("GET", `v1/persons/${personId}/faces/${face.id}/image`, { raw: true }));
    thumbnails.set(face.id, URL.createObjectURL(await response.blob()));
  }
  return thumbnails.get(face.id);
}

const cardsInView = new IntersectionObserver((entries) => {
  for (const entry of entries) {
    if (!entry.isIntersecting) continue;
    cardsInView.unobserve(entry.target);
    guarded(() => fillFaces(entry.target.person, entry.target), false);
  }
}, { rootMargin: "200px" });

async function loadPersons() {
  const shown = ++personsShown;
  await guarded(async () => {
    const query = personQuery;
    const search = query ? `&name=${encodeURIComponent(query)}` : "";
    const page = await api("GET", `v1/persons?offset=${personOffset}&limit=${PAGE_SIZE}${search}`);
    if (shown !== personsShown) return;
    if (page.items.length === 0 && personOffset > 0) { // the last page emptied (a deletion): show the one before
      personOffset = Math.max(0, Math.floor((page.total - 1) / PAGE_SIZE) * PAGE_SIZE);
      return loadPersons();
    }
    const everyone = query ? (await api("GET", "v1/persons?limit=1")).total : page.total;
    if (shown !== personsShown) return;
    $("#person-count").textContent = `${page.total} of ${everyone} person(s)`;
    const last = personOffset + page.items.length;
    $("#person-range").textContent = page.total ? `${personOffset + 1}–${last} of ${page.total}` : "";
    $("#person-prev").disabled = personOffset === 0;
    $("#person-next").disabled = last >= page.total;
    const cards = page.items.map(personCard);
    $("#person-list").replaceChildren(...cards);
    for (const card of cards) cardsInView.observe(card);
  }, false);
}

function personCard(person) {
  const nameInput = el("input", { value: person.name, maxlength: "200", "aria-label": "name" });
  const card = el(
    "li",
    { class: "card person", "data-person-id": person.id },
    el("div", { class: "person-head" },
      el("strong", { class: "person-name" }, person.name),
      el("span", { class: "muted" }, ` ${person.face_count} sample(s) · ${person.id}`)),
    el("div", { class: "faces" }),
    el("div", { class: "actions" },
      el("label", { class: "file" }, "Add photo ",
        el("input", { type: "file", accept: "image/*", class: "enrol-file", onchange: (e) => enrolFiles(person, e.target) })),
      el("button", { type: "button", class: "secondary", onclick: () => openCamera(person) }, "Camera"),
      el("form", { class: "inline", onsubmit: (e) => { e.preventDefault(); rename(person, nameInput.value); } },
        nameInput, el("button", { type: "submit", class: "secondary" }, "Rename")),
      el("button", { type: "button", class: "danger", onclick: () => removePerson(person) }, "Delete")),
  );
  card.person = person;
  return card;
}

async function fillFaces(person, card) {
  const box = card.querySelector(".faces");
  const faces = (await limited(() => api("GET", `v1/persons/${person.id}/faces`))).items;
  const items = await Promise.all(
    faces.map(async (face) => {
      const img = el("img", { class: "thumb", alt: `sample of ${person.name}`, title: qualityTitle(face) });
      try {
        img.src = await thumbnail(person.id, face);
      } catch (error) {
        img.alt = error.code === "face_not_found" ? "image not kept" : "unavailable";
      }
      const remove = el("button", { type: "button", class: "remove", title: "remove this sample",
        onclick: () => guarded(async () => {
          await api("DELETE", `v1/persons/${person.id}/faces/${face.id}`);
          await loadPersons();
        }) }, "×");
      const weak = Boolean(face.quality && face.quality.flagged);
      return el("figure", { class: weak ? "face weak" : "face", "data-face-id": face.id },
        img, remove, el("figcaption", { class: "quality" }, qualityCaption(face)));
    }),
  );
  box.replaceChildren(...items);
}

// A sample's quality report (GET /v1/persons/{id}/faces): a one-line caption under its thumbnail, every
// measure in its tooltip; a sample enrolled below the bar (force=true) is marked weak with what it missed.
const MEASURE_LABELS = {
  eye_distance_px: "eyes", sharpness: "sharpness", yaw_deg: "yaw", pitch_deg: "pitch",
  detector_score: "detector", embedding_norm: "norm",
};

function shortfallText(s) {
  const value = Number.isInteger(s.value) ? s.value : s.value.toFixed(s.bar < 1 ? 3 : 1);
  return s.rule === "min" ? `${MEASURE_LABELS[s.measure]} ${value} < ${s.bar}` : `${MEASURE_LABELS[s.measure]} ${value} beyond ±${s.bar}`;
}

function qualityCaption(face) {
  const q = face.quality;
  if (!q) return "no quality report";
  if (q.flagged) return `weak: ${q.shortfalls.map((s) => MEASURE_LABELS[s.measure]).join(", ")}`;
  return `eyes ${q.eye_distance_px.toFixed(0)} px · yaw ${q.yaw_deg.toFixed(0)}°`;
}

function qualityTitle(face) {
  const q = face.quality;
  if (!q) return `yaw ${face.pose.yaw.toFixed(0)}° · enrolled before quality reports`;
  const lines = [
    `eyes ${q.eye_distance_px.toFixed(1)} px apart, face ${q.face_px.toFixed(0)} px`,
    `sharpness ${q.sharpness.toFixed(3)}`,
    `yaw ${q.yaw_deg.toFixed(0)}°, pitch ${q.pitch_deg.toFixed(0)}°`,
    `detector ${q.detector_score.toFixed(2)}, embedding norm ${q.embedding_norm.toFixed(1)}`,
  ];
  if (q.flagged) lines.push(`enrolled below the bar: ${q.shortfalls.map(shortfallText).join("; ")}`);
  return lines.join("\n");
}

async function enrol(person, blob, filename) {
  const send = (force) => api("POST", `v1/persons/${person.id}/faces`, { form: imageForm(blob, filename, force ? { force: "true" } : {}) });
  try {
    await send(false);
    say(`Enrolled a photo of ${person.name}.`, "ok");
  } catch (error) {
    if (error.code === "duplicate_face") say(`${person.name} already has this photo.`, "error");
    else if (error.code === "low_quality") {
      const reasons = (error.detail.reasons || []).map(shortfallText).join("; ");
      if (window.confirm(`This photo of ${person.name} misses the enrolment quality bar (${reasons}). Enrol it anyway, marked weak?`)) {
        await send(true);
        say(`Enrolled a weak photo of ${person.name} (${reasons}).`, "ok");
      } else {
        say(`Not enrolled: the photo of ${person.name} misses the quality bar (${reasons}).`, "error");
      }
    } else throw error;
  }
}

async function enrolFiles(person, input) {
  await guarded(async () => {
    for (const file of input.files) await enrol(person, file, file.name);
    await loadPersons();
  });
}

async function rename(person, name) {
  await guarded(async () => {
    await api("PATCH", `v1/persons/${person.id}`, { json: { name: name.trim() } });
    await loadPersons();
  });
}

async function removePerson(person) {
  if (!window.confirm(`Delete ${person.name} and all ${person.face_count} sample(s)?`)) return;
  await guarded(async () => {
    await api("DELETE", `v1/persons/${person.id}`);
    say(`Deleted ${person.name}.`, "ok");
    await loadPersons();
  });
}

$("#create-person").addEventListener("submit", (event) => {
  event.preventDefault();
  guarded(async () => {
    const name = $("#new-person-name").value.trim();
    await api("POST", "v1/persons", { json: { name } });
    $("#new-person-name").value = "";
    say(`Created ${name}.`, "ok");
    await loadPersons();
  });
});
let searchTimer = null;
$("#person-search").addEventListener("input", () => {
  clearTimeout(searchTimer);
  searchTimer = setTimeout(() => {
    const query = $("#person-search").value.trim();
    if (query === personQuery) return; // e.g. a space typed: same search, keep the page
    personQuery = query;
    personOffset = 0;
    loadPersons();
  }, SEARCH_DELAY_MS);
});
$("#person-prev").addEventListener("click", () => { personOffset = Math.max(0, personOffset - PAGE_SIZE); loadPersons(); });
$("#person-next").addEventListener("click", () => { personOffset += PAGE_SIZE; loadPersons(); });

// Camera enrolment (getUserMedia works on localhost and https origins).
let cameraPerson = null;
async function openCamera(person) {
  await guarded(async () => {
    if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
      throw new Error("this browser gives no camera here (it needs https or localhost)");
    }
    const stream = await navigator.mediaDevices.getUserMedia({ video: true, audio: false });
    cameraPerson = person;
    $("#camera-video").srcObject = stream;
    $("#camera-target").textContent = person.name;
    $("#camera-panel").hidden = false;
  });
}
function closeCamera() {
  const stream = $("#camera-video").srcObject;
  if (stream) stream.getTracks().forEach((track) => track.stop());
  $("#camera-video").srcObject = null;
  $("#camera-panel").hidden = true;
  cameraPerson = null;
}
$("#camera-close").addEventListener("click", closeCamera);
$("#camera-capture").addEventListener("click", () => guarded(async () => {
  const video = $("#camera-video");
  const canvas = el("canvas", { width: video.videoWidth, height: video.videoHeight });
  canvas.getContext("2d").drawImage(video, 0, 0);
  const blob = await new Promise((resolve) => canvas.toBlob(resolve, "image/jpeg", 0.92));
  await enrol(cameraPerson, blob, "camera.jpg");
  await loadPersons();
}));

// ---- recognize ------------------------------------------------------------------------------------------
function pct(value) {
  return value === null || value === undefined ? "–" : value.toFixed(2);
}

function drawFaces(canvas, image, faces) {
  const scale = Math.min(1, 960 / image.width);
  canvas.width = Math.round(image.width * scale);
  canvas.height = Math.round(image.height * scale);
  const ctx = canvas.getContext("2d");
  ctx.drawImage(image, 0, 0, canvas.width, canvas.height);
  ctx.lineWidth = 2;
  ctx.font = "bold 14px sans-serif";
  faces.forEach((face, i) => {
    const [x, y, w, h] = face.box.map((v) => v * scale);
    const known = Boolean(face.identity);
    ctx.strokeStyle = known ? "#1a7f37" : "#c62828";
    ctx.strokeRect(x, y, w, h);
    ctx.fillStyle = "#ffb300";
    for (const [lx, ly] of face.landmarks) {
      ctx.beginPath();
      ctx.arc(lx * scale, ly * scale, 2.5, 0, 2 * Math.PI);
      ctx.fill();
    }
    const label = `${i + 1}: ${known ? face.identity.name : "unknown"}  frc ${pct(face.frc)}`;
    const width = ctx.measureText(label).width + 8;
    ctx.fillStyle = known ? "#1a7f37" : "#c62828";
    ctx.fillRect(x, Math.max(0, y - 20), width, 20);
    ctx.fillStyle = "#fff";
    ctx.fillText(label, x + 4, Math.max(14, y - 5));
  });
}

function candidatesText(face) {
  if (!Array.isArray(face.candidates) || face.candidates.length === 0) return "–";
  return face.candidates
    .map((c) => `${c.name || c.person_id} (${pct(c.confidence !== undefined ? c.confidence : c.distance)})`)
    .join(", ");
}

$("#recognize-file").addEventListener("change", (event) => guarded(async () => {
  const file = event.target.files[0];
  if (!file) return;
  const result = await api("POST", "v1/recognize", { form: imageForm(file, file.name) });
  const image = await createImageBitmap(file);
  drawFaces($("#recognize-canvas"), image, result.faces);
  $("#recognize-summary").textContent =
    `${result.faces.length} face(s), threshold ${result.threshold.toFixed(3)}, ` +
    `${Object.values(result.timings_ms).reduce((a, b) => a + b, 0).toFixed(0)} ms`;
  $("#recognize-table tbody").replaceChildren(...result.faces.map((face, i) => el("tr", {},
    el("td", {}, i + 1),
    el("td", { class: "identity" }, face.identity ? face.identity.name : "unknown"),
    el("td", {}, pct(face.distance)),
    el("td", {}, pct(face.frc)),
    el("td", {}, pct(face.confidence)),
    el("td", {}, candidatesText(face)),
    el("td", {}, `${face.pose.yaw.toFixed(0)}°`),
    el("td", {}, face.identity
      ? el("button", { type: "button", class: "danger not-this", onclick: () => correctFace(file, i, face.identity) },
        `Not ${face.identity.name}`)
      : ""))));
}));

// "That's not X" on a recognize answer: the same image goes back with the person it was named as.
function correctFace(file, index, identity) {
  return guarded(async () => {
    await api("POST", "v1/corrections", {
      form: imageForm(file, file.name, { person_id: identity.person_id, face_index: index }),
    });
    say(`Corrected: face ${index + 1} is not ${identity.name}; it will not be named so again.`, "ok");
  });
}

// ---- sessions -------------------------------------------------------------------------------------------
let sessionId = null;
let frameNumber = 0;

async function synthesizedViews(file) {
  try {
    const result = await api("POST", "v1/synthesize", { form: imageForm(file, file.name, { format: "jpeg" }) });
    return result.views.map((view) => view.ok
      ? el("figure", { class: "view" }, el("img", { class: "thumb", src: `data:${view.media_type};base64,${view.image_base64}`, alt: `synthesized ${view.yaw_delta}°` }), el("figcaption", {}, `${view.yaw_delta > 0 ? "+" : ""}${view.yaw_delta}°`))
      : el("span", { class: "muted" }, `${view.yaw_delta}°: ${view.reason}`));
  } catch (error) {
    return [el("span", { class: "muted" }, error.code || "no view")];
  }
}

$("#session-form").addEventListener("submit", (event) => {
  event.preventDefault();
  guarded(async () => {
    const file = $("#session-file").files[0];
    const fields = { session_id: sessionId };
    if (sessionId) {
      fields.moved_deg = $("#session-moved").value;
      fields.moved = $("#session-blocked").checked ? "false" : "true";
    }
    const answer = await api("POST", "v1/next-move", { form: imageForm(file, file.name, fields) });
    sessionId = answer.done ? null : answer.session_id;
    frameNumber += 1;
    $("#session-id").textContent = `${answer.session_id}${answer.done ? " (done)" : ""}`;
    $("#session-moved").value = answer.done ? "" : answer.yaw_change_deg;
    const views = await synthesizedViews(file);
    const thumb = el("img", { class: "thumb", src: URL.createObjectURL(file), alt: "frame" });
    $("#session-table tbody").append(el("tr", {},
      el("td", {}, frameNumber), el("td", {}, thumb),
      el("td", { class: `action ${answer.action}` }, answer.action),
      el("td", {}, `${answer.yaw_change_deg.toFixed(1)}°`),
      el("td", {}, answer.identity ? answer.identity.name : "unknown"),
      el("td", {}, pct(answer.frc)),
      el("td", {}, answer.reason),
      el("td", { class: "views" }, ...views)));
  });
});

$("#session-reset").addEventListener("click", () => {
  sessionId = null;
  frameNumber = 0;
  $("#session-id").textContent = "–";
  $("#session-moved").value = "";
  $("#session-table tbody").replaceChildren();
});

let watchTimer = null;
async function pollSession(id) {
  try {
    const state = await api("GET", `v1/sessions/${encodeURIComponent(id)}`);
    $("#watch-state").textContent = JSON.stringify(state, null, 2);
  } catch (error) {
    $("#watch-state").textContent = error.message;
    if (error.status === 404) stopWatching();
  }
}
function stopWatching() {
  if (watchTimer) clearInterval(watchTimer);
  watchTimer = null;
}
function watch(id) {
  stopWatching();
  $("#watch-id").value = id;
  pollSession(id);
  watchTimer = setInterval(() => pollSession(id), 1000);
}
$("#watch-form").addEventListener("submit", (event) => {
  event.preventDefault();
  watch($("#watch-id").value.trim());
});
$("#watch-stop").addEventListener("click", stopWatching);

let liveTimer = null;
function decisionCell(decision, key) {
  if (!decision) return "–";
  const value = decision[key];
  if (value === undefined || value === null) return "–";
  if (typeof value === "number") return value.toFixed(2);
  if (typeof value === "object") return value.name || value.person_id || "–";
  return String(value);
}
async function refreshLive() {
  try {
    const page = await api("GET", "v1/sessions?limit=50");
    $("#live-count").textContent = `${page.items.length} shown of ${page.total} live`;
    $("#live-table tbody").replaceChildren(...page.items.map((s) => el("tr", {},
      el("td", {}, el("code", {}, s.session_id)),
      el("td", {}, s.policy),
      el("td", {}, s.frames),
      el("td", {}, s.step),
      el("td", { class: `action ${decisionCell(s.last_decision, "action")}` }, decisionCell(s.last_decision, "action")),
      el("td", {}, decisionCell(s.last_decision, "identity")),
      el("td", {}, decisionCell(s.last_decision, "frc")),
      el("td", {}, s.done ? "yes" : "no"),
      el("td", {}, `${s.expires_in_s.toFixed(0)} s`),
      el("td", {}, el("button", { type: "button", class: "secondary", onclick: () => watch(s.session_id) }, "Watch")),
      el("td", {}, s.last_decision && s.last_decision.identity
        ? el("button", { type: "button", class: "danger not-this", onclick: () => correctSession(s) },
          `Not ${s.last_decision.identity.name}`)
        : ""))));
  } catch (error) {
    $("#live-count").textContent = error.message;
  }
}
// "That's not X" on a session's answer: its real frames are linked to the person it named.
function correctSession(s) {
  return guarded(async () => {
    await api("POST", `v1/sessions/${encodeURIComponent(s.session_id)}/correction`);
    say(`Corrected: session ${s.session_id.slice(0, 8)}… did not see ${s.last_decision.identity.name}.`, "ok");
  });
}

function startLive() {
  stopLive();
  refreshLive();
  liveTimer = setInterval(refreshLive, 2000);
}
function stopLive() {
  if (liveTimer) clearInterval(liveTimer);
  liveTimer = null;
}

// ---- corrections ----------------------------------------------------------------------------------------
async function loadCorrections() {
  await guarded(async () => {
    const page = await api("GET", "v1/corrections?limit=500");
    $("#correction-count").textContent = `${page.items.length} shown of ${page.total}`;
    $("#corrections-table tbody").replaceChildren(...page.items.map((c) => el("tr", {},
      el("td", { class: "identity" }, c.person_name || c.person_id),
      el("td", {}, c.origin === "session" ? `session ${c.source.slice(0, 8)}…` : `image ${c.source.slice(0, 8)}…`),
      el("td", {}, c.faces),
      el("td", {}, c.created_by || "–"),
      el("td", {}, new Date(c.created_at).toLocaleString()),
      el("td", {}, el("button", { type: "button", class: "secondary undo", onclick: () => undoCorrection(c) }, "Undo")))));
  }, false);
}

function undoCorrection(c) {
  return guarded(async () => {
    await api("DELETE", `v1/corrections/${encodeURIComponent(c.id)}`);
    say(`Undone: ${c.person_name || c.person_id} may be named for that face again.`, "ok");
    await loadCorrections();
  });
}

// ---- evaluation -----------------------------------------------------------------------------------------
async function loadPlots() {
  const box = $("#plots");
  try {
    const index = await (await fetch(new URL("console/eval/index.json", ROOT))).json();
    if (!index.plots.length) throw new Error("none");
    box.replaceChildren(...index.plots.map((name) => el("figure", { class: "plot" },
      el("img", { src: new URL(`console/eval/${encodeURIComponent(name)}`, ROOT).href, alt: name }),
      el("figcaption", {}, name))));
  } catch (_) {
    box.replaceChildren(el("p", { class: "muted" }, "No evaluation plots are configured on this service."));
  }
}

showKeyState();
route();
