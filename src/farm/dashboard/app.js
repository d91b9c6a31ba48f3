// portalfarm dashboard: plain JS, no build step, embedded in the binary.
//
// Live preview: the job's server-sent events (read with fetch so the
// bearer token travels in a header) announce each merged unit with its
// rectangle; the page fetches only that rectangle
// (GET /v1/jobs/{id}/image?x0&y0&x1&y1) and draws it onto the canvas.
// Fetches are coalesced (one per distinct rectangle, at most 4 at once);
// if more than 48 rectangles queue up, they are replaced by a single
// whole-image fetch. The whole image is fetched only when a job is opened
// (if it has units already), when the stream reconnects, and once when it
// ends; rectangles drawn while one is on its way are drawn again over it.
'use strict';

const TOKEN_KEY = 'portalfarm.clientToken';
const MAX_INFLIGHT = 4;
const MAX_QUEUED_RECTS = 48;
// Options of a poll's requests (see oneAtATime).
const POLL = { timeoutMs: 15000 };
// An image fetch given up after this: four that hung (a half-open
// connection) held every slot, and the view drew nothing more.
const IMAGE_TIMEOUT_MS = 120000;
const $ = (id) => document.getElementById(id);

const app = {
  token: sessionStorage.getItem(TOKEN_KEY) || '',
  tokenWaiters: [],
  scenes: [],
  jobs: new Map(),
  current: null,
  // The job table's rows by job id, and their order (see renderJobs).
  rows: new Map(),
  rowOrder: '',
  ready: false,
  // How long an event stream may say nothing (the server's keep-alive
  // comes every 15 s); a test shortens it.
  streamSilenceMs: 45000,
};
window.portalfarm = app;

// ------------------------------------------------------------ API + token

function authHeaders(extra) {
  const h = Object.assign({}, extra || {});
  if (app.token) h['Authorization'] = 'Bearer ' + app.token;
  return h;
}

function askToken() {
  $('token-dialog').hidden = false;
  $('token-input').focus();
  return new Promise((resolve) => app.tokenWaiters.push(resolve));
}

// fetch with the client token; on 401 asks for the token once and retries.
// `opts.timeoutMs` bounds each request (not the wait for a token).
async function api(path, opts) {
  opts = opts || {};
  for (;;) {
    const sent = app.token;
    const o = Object.assign({}, opts, { headers: authHeaders(opts.headers) });
    delete o.timeoutMs;
    if (opts.timeoutMs) {
      const t = AbortSignal.timeout(opts.timeoutMs);
      // The caller's signal and the time's, where the browser can join
      // them (else the caller's alone, as before).
      o.signal = !opts.signal ? t : (AbortSignal.any ? AbortSignal.any([opts.signal, t]) : opts.signal);
    }
    const r = await fetch(path, o);
    if (r.status !== 401) return r;
    // A token given while this request was on its way (the page's first
    // requests all meet a 401, not all at once): try it before asking
    // again, or the dialog would come back for a token already given.
    if (app.token !== sent) continue;
    await askToken();
  }
}

async function apiJson(path, opts) {
  const r = await api(path, opts);
  let body = null;
  try { body = await r.json(); } catch (_) { body = null; }
  return { ok: r.ok, status: r.status, body };
}

function setConn(text) { $('conn').textContent = text; }

// ------------------------------------------------------------ formatting

function fmtSeconds(s) {
  if (s == null || !isFinite(s)) return '–';
  if (s < 10) return s.toFixed(1) + ' s';
  s = Math.round(s);
  if (s < 60) return s + ' s';
  const m = Math.floor(s / 60), r = s % 60;
  if (m < 60) return m + ' m ' + String(r).padStart(2, '0') + ' s';
  return Math.floor(m / 60) + ' h ' + String(m % 60).padStart(2, '0') + ' m';
}

function fmtCount(n) {
  if (n == null) return '–';
  if (n >= 1e9) return (n / 1e9).toFixed(2) + ' G';
  if (n >= 1e6) return (n / 1e6).toFixed(2) + ' M';
  if (n >= 1e4) return (n / 1e3).toFixed(1) + ' k';
  return String(Math.round(n));
}

function pct(p) { return Math.floor((p.fraction || 0) * 1000) / 10; }
function unitPct(p) { return p.units_total ? Math.floor(p.units_done / p.units_total * 1000) / 10 : 0; }
function terminal(state) { return state === 'completed' || state === 'failed' || state === 'canceled'; }

// The server's render time once a job has started; a queued job shows how
// long it has waited instead (by this browser's clock), labelled so.
function elapsedText(job) {
  const t = job.timings;
  if (t.render_seconds != null) return fmtSeconds(t.render_seconds);
  // (A browser clock behind the server's showed "queued -3.0 s".)
  if (job.state === 'queued') return 'queued ' + fmtSeconds(Math.max(0, Date.now() - t.created_ms) / 1000);
  return fmtSeconds(null);
}

function el(tag, attrs, ...kids) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === 'class') e.className = v;
    else if (k.startsWith('on')) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const k of kids) e.append(k instanceof Node ? k : String(k));
  return e;
}

function setBar(bar, percent) {
  bar.setAttribute('aria-valuenow', String(percent));
  bar.firstElementChild.style.width = Math.min(100, percent) + '%';
}

function bar(percent, cls) {
  const b = el('div', { class: 'bar', role: 'progressbar', 'aria-valuemin': '0', 'aria-valuemax': '100' },
    el('div', { class: 'fill' + (cls ? ' ' + cls : '') }));
  setBar(b, percent);
  return b;
}

// ------------------------------------------------------------ scenes + submit

function renderGutter(badLine) {
  const g = $('gutter');
  const n = Math.max(1, $('scene-text').value.split('\n').length);
  g.replaceChildren();
  for (let i = 1; i <= n; i++) {
    g.append(i === badLine ? el('span', { class: 'bad' }, String(i)) : String(i));
    g.append('\n');
  }
  g.scrollTop = $('scene-text').scrollTop;
}

function showSceneError(msg, line) {
  const box = $('scene-error');
  box.hidden = !msg;
  box.textContent = msg && line && !/^line \d+/i.test(msg) ? 'Line ' + line + ': ' + msg : msg;
  box.dataset.line = line ? String(line) : '';
  renderGutter(line || 0);
  if (line) {
    const ta = $('scene-text');
    const lh = parseFloat(getComputedStyle(ta).lineHeight) || 18;
    ta.scrollTop = Math.max(0, (line - 3) * lh);
    $('gutter').scrollTop = ta.scrollTop;
  }
}

// The bundled scenes. Start-up waits for the first try only; a failed one
// (a coordinator restarting as the page loaded) is asked again in the
// background, after a pause doubling from 1 s to 30 s, until answered:
// one failure left the list empty and the page never started.
async function loadScenes() {
  // A late list leaves a scene typed meanwhile alone.
  const once = async (late) => {
    let r = null;
    try { r = await apiJson('/v1/scenes', POLL); } catch (_) { r = null; }
    if (!(r && r.ok && r.body)) return false;
    app.scenes = r.body.scenes;
    const sel = $('scene-select');
    for (const s of app.scenes) sel.append(el('option', { value: s.name }, s.name));
    const pick = app.scenes.find((s) => s.name === 'hallway') || app.scenes[0];
    if (pick && !(late && $('scene-text').value)) { sel.value = pick.name; pickScene(); }
    return true;
  };
  if (await once(false)) return;
  (async () => {
    for (let pause = 1000; ; pause = Math.min(pause * 2, 30000)) {
      await new Promise((res) => setTimeout(res, pause));
      if (await once(true)) return;
    }
  })();
}

function pickScene() {
  const s = app.scenes.find((x) => x.name === $('scene-select').value);
  $('scene-desc').textContent = s ? s.description : '';
  if (s) {
    $('scene-text').value = s.text;
    if (!$('f-name').value || app.scenes.some((x) => x.name === $('f-name').value)) $('f-name').value = s.name;
  }
  showSceneError('', 0);
}

function numField(id) {
  const v = $(id).value.trim();
  if (v === '') return undefined;
  const n = Number(v);
  return Number.isFinite(n) ? n : v;
}

async function submitJob(ev) {
  ev.preventDefault();
  const settings = {};
  const put = (k, v) => { if (v !== undefined && v !== '') settings[k] = v; };
  put('width', numField('f-width'));
  put('height', numField('f-height'));
  put('spp', numField('f-spp'));
  put('samples_per_pass', numField('f-spass'));
  put('tile', numField('f-tile'));
  put('integrator', $('f-integrator').value);
  put('portal_light', $('f-portal').value);
  const body = {
    scene: $('scene-text').value,
    name: $('f-name').value,
    priority: numField('f-priority') || 0,
    settings,
  };
  $('submit-btn').disabled = true;
  $('submit-status').textContent = 'submitting…';
  try {
    const r = await apiJson('/v1/jobs', {
      method: 'POST',
      headers: { 'Content-Type': 'application/json' },
      body: JSON.stringify(body),
    });
    if (r.ok && r.body) {
      showSceneError('', 0);
      $('submit-status').textContent = 'submitted ' + r.body.id;
      app.jobs.set(r.body.id, r.body);
      renderJobs();
      openJob(r.body.id);
    } else {
      const e = r.body || { detail: 'HTTP ' + r.status };
      $('submit-status').textContent = 'rejected';
      showSceneError((e.error === 'invalid_scene' ? '' : (e.error || 'error') + ': ') + e.detail, e.line || 0);
    }
  } catch (e) {
    $('submit-status').textContent = 'could not reach the coordinator';
  } finally {
    $('submit-btn').disabled = false;
  }
}

// ------------------------------------------------------------ job list

// Pages of unfinished jobs followed past the newest hundred: a dashboard
// with more than this many queued or running jobs shows the newest of them.
const MAX_UNFINISHED_PAGES = 10;

// The newest hundred jobs, and every unfinished one: a job still queued or
// running behind a hundred newer ones keeps its row and its Cancel button.
async function listJobs() {
  const r = await apiJson('/v1/jobs?limit=100', POLL);
  if (!r.ok || !r.body) return { status: r.status };
  let jobs = r.body.jobs;
  if (r.body.next) {
    // Queued first: a job that starts between the two lists is in both.
    for (const st of ['queued', 'running']) {
      let before = r.body.next;
      for (let page = 0; before && page < MAX_UNFINISHED_PAGES; page++) {
        const m = await apiJson('/v1/jobs?state=' + st + '&limit=500&before=' + encodeURIComponent(before), POLL);
        if (!m.ok || !m.body) return { status: m.status };
        jobs = jobs.concat(m.body.jobs);
        before = m.body.next;
      }
    }
  }
  return { status: r.status, jobs };
}

async function refreshJobs() {
  try {
    const r = await listJobs();
    if (!r.jobs) { setConn('coordinator answered ' + r.status); return; }
    setConn('connected · ' + new Date().toLocaleTimeString());
    const seen = new Set();
    const cur = app.current;
    for (const j of r.jobs) {
      seen.add(j.id);
      const had = app.jobs.get(j.id);
      // An end is final: a poll answered before the stream brought it
      // does not undo it.
      if (had && terminal(had.state) && !terminal(j.state)) continue;
      // The open job's live progress is fresher than a poll's; the rest
      // of the poll (timings, workers, counts) is kept, which progress
      // events do not bring.
      if (cur && cur.id === j.id && had && !terminal(j.state) && had.progress.samples_done > j.progress.samples_done) {
        j.progress = had.progress;
      }
      app.jobs.set(j.id, j);
      // An end the poll saw first (the stream stalled, or was refused):
      // the job view shows it, and its last image, as the stream's would.
      if (cur && cur.id === j.id && !cur.ended && terminal(j.state)) {
        onJob(cur, j);
        cur.ended = true;
        requestFull(cur);
      }
    }
    for (const id of [...app.jobs.keys()]) if (!seen.has(id) && !(app.current && app.current.id === id)) app.jobs.delete(id);
    renderJobs();
  } catch (_) {
    setConn('coordinator unreachable');
  }
}

// The job table, row by row: a row is built again only when what it shows
// changed (its elapsed time is set in place), and the rows are put back in
// the table only when their order did. Every progress event of the open
// job rebuilt every row: 60-80 ms with 1200 jobs listed, the page frozen
// for as long as a job rendered.
function renderJobs() {
  const rows = [...app.jobs.values()].sort((a, b) => b.timings.created_ms - a.timings.created_ms);
  $('jobs-empty').hidden = rows.length > 0;
  const kept = new Map();
  const trs = rows.map((j) => {
    const row = freshRow(j);
    kept.set(j.id, row);
    return row.tr;
  });
  app.rows = kept;
  const body = $('job-rows');
  const order = rows.map((j) => j.id).join('\n');
  if (order !== app.rowOrder || body.children.length !== trs.length) {
    body.replaceChildren(...trs);
    app.rowOrder = order;
    return;
  }
  trs.forEach((tr, i) => { if (body.children[i] !== tr) body.children[i].replaceWith(tr); });
}

// Job `j`'s row: the one shown if what it shows is unchanged (its elapsed
// time set in place), else a new one.
function freshRow(j) {
  const selected = !!(app.current && app.current.id === j.id);
  const key = JSON.stringify([j.name, j.state, j.priority, j.progress, selected]);
  let row = app.rows.get(j.id);
  if (!row || row.key !== key) row = jobRow(j, selected, key);
  const elapsed = elapsedText(j);
  if (row.elapsed.textContent !== elapsed) row.elapsed.textContent = elapsed;
  return row;
}

// The open job's row alone, for its progress events (which come as fast as
// its units merge): the whole table, even kept, cost 5 ms an event with 1200
// jobs listed.
function renderJobRow(id) {
  const j = app.jobs.get(id);
  const old = app.rows.get(id);
  if (!j || !old || !old.tr.isConnected) { renderJobs(); return; }
  const row = freshRow(j);
  if (row !== old) { old.tr.replaceWith(row.tr); app.rows.set(id, row); }
}

function jobRow(j, selected, key) {
  const p = j.progress;
  const cancel = terminal(j.state) ? '' :
    el('button', { type: 'button', class: 'danger', 'data-cancel': j.id, onclick: () => cancelJob(j.id) }, 'Cancel');
  const elapsed = el('td', {});
  const tr = el('tr', { 'data-job': j.id, class: selected ? 'selected' : '' },
    el('td', {}, el('a', { onclick: () => openJob(j.id), title: j.id }, j.name || j.id)),
    el('td', {}, el('span', { class: 'state ' + j.state }, j.state)),
    el('td', {}, el('div', { class: 'progress-cell' },
      bar(pct(p)), bar(unitPct(p), 'units'),
      el('small', {}, pct(p) + ' % samples · units ' + p.units_done + '/' + p.units_total))),
    elapsed,
    el('td', {}, terminal(j.state) ? '–' : fmtSeconds(p.eta_seconds)),
    el('td', {}, String(j.priority)),
    el('td', {}, cancel));
  return { key, tr, elapsed };
}

async function cancelJob(id) {
  const r = await apiJson('/v1/jobs/' + encodeURIComponent(id), { method: 'DELETE' });
  if (r.ok && r.body) { app.jobs.set(id, r.body); renderJobs(); if (app.current && app.current.id === id) renderJobView(r.body); }
}

// ------------------------------------------------------------ job view

function renderJobView(job) {
  $('job-view').hidden = false;
  $('job-title').textContent = job.name || job.id;
  $('job-title').title = job.id;
  const st = $('job-state');
  st.textContent = job.state;
  st.className = 'state ' + job.state;
  renderProgress(job.progress);
  const t = job.timings;
  const bits = ['id ' + job.id, 'elapsed ' + elapsedText(job)];
  if (!terminal(job.state) && job.progress.eta_seconds != null) bits.push('ETA ' + fmtSeconds(job.progress.eta_seconds));
  if (t.finished_ms) bits.push('finished ' + new Date(t.finished_ms).toLocaleTimeString());
  $('job-times').textContent = bits.join(' · ');
  $('job-cancel').hidden = terminal(job.state);
  const errs = [];
  if (job.error) errs.push(job.error);
  if (job.non_finite_count) {
    const first = job.non_finite.map((n) => '(' + n.x + ', ' + n.y + ') sample ' + n.sample).join(', ');
    errs.push(job.non_finite_count + ' non-finite samples (counted as zero): ' + first);
  }
  if (job.clipped_count) errs.push(job.clipped_count + ' samples clipped at radiance 2^31 (the image is darker there)');
  if (app.current && app.current.streamError) errs.push(app.current.streamError);
  $('job-errors').textContent = errs.length ? errs.join('\n') : 'none';
  $('job-errors').className = errs.length ? 'error' : 'muted';
  $('job-workers').replaceChildren(...(job.workers || []).map((w) =>
    el('li', { title: w.worker_id }, (w.name || w.worker_id) + ' — ' + w.units + (w.units === 1 ? ' unit' : ' units'))));
  if (!(job.workers || []).length) $('job-workers').append(el('li', { class: 'muted' }, 'nobody yet'));
  const others = job.other_workers;
  if (others) $('job-workers').append(el('li', { class: 'muted' },
    'and ' + others.workers + ' more — ' + others.units + (others.units === 1 ? ' unit' : ' units')));
  $('job-settings').replaceChildren(...Object.entries(job.settings).map(([k, v]) =>
    el('tr', {}, el('td', {}, k), el('td', {}, typeof v === 'object' ? JSON.stringify(v) : String(v)))));
}

function renderProgress(p) {
  setBar($('job-bar-samples'), pct(p));
  setBar($('job-bar-units'), unitPct(p));
  $('job-pct').textContent = pct(p) + ' %';
  $('job-units').textContent = p.units_done + '/' + p.units_total;
}

function openJob(id) {
  if (app.current) { app.current.abort.abort(); app.current.stream.abort(); }
  const job = app.jobs.get(id);
  const cur = {
    id,
    abort: new AbortController(),
    queue: new Map(),
    wantFull: false,
    inflight: 0,
    seq: 0,
    fullDrawnSeq: 0,
    fullsInflight: 0,
    newerRects: new Map(),
    // Per rectangle, the fetch (seq) last drawn there.
    rectSeq: new Map(),
    ended: false,
    streamError: '',
    // The event stream's own: let go while the tab is hidden.
    stream: new AbortController(),
    following: false,
  };
  app.current = cur;
  history.replaceState(null, '', '#job/' + encodeURIComponent(id));
  const canvas = $('preview');
  if (job) {
    canvas.width = job.settings.width;
    canvas.height = job.settings.height;
    renderJobView(job);
  }
  canvas.getContext('2d').clearRect(0, 0, canvas.width, canvas.height);
  renderJobs();
  followEvents(cur);
}

function onJob(cur, job) {
  const canvas = $('preview');
  if (canvas.width !== job.settings.width || canvas.height !== job.settings.height) {
    canvas.width = job.settings.width;
    canvas.height = job.settings.height;
  }
  app.jobs.set(job.id, job);
  renderJobView(job);
  renderJobs();
}

// Reads the SSE stream with fetch (EventSource cannot send a bearer token).
// A refused stream is asked again after a pause doubling from 1 s to 30 s
// (a 503 is the coordinator's "retry"); only a job gone (404) ends it.
async function followEvents(cur) {
  if (cur.following) return;
  cur.following = true;
  try {
    // Shown again while the last subscription was ending: another.
    while (!cur.abort.signal.aborted && !cur.ended && !document.hidden) {
      if (await followEventsWhileShown(cur) === 'gone') return;
    }
  } finally { cur.following = false; }
}

// A hidden tab holds no stream: browsers give a host six HTTP/1.1
// connections across all tabs, and each tab with a job open held one for
// up to --events-max-secs, so the sixth tab's polls and images waited
// behind them. Shown again, it subscribes again (whose first state event
// fetches the whole image so far).
function onVisibility() {
  const cur = app.current;
  if (!cur || cur.ended) return;
  if (document.hidden) cur.stream.abort();
  else followEvents(cur);
}

async function followEventsWhileShown(cur) {
  let first = true;
  let pause = 1000;
  cur.stream = new AbortController();
  const stopped = () => cur.abort.signal.aborted || cur.stream.signal.aborted;
  while (!stopped() && !cur.ended && !document.hidden) {
    try {
      const r = await api('/v1/jobs/' + encodeURIComponent(cur.id) + '/events', { signal: cur.stream.signal });
      if (r.status === 404) { cur.streamError = 'event stream: the job is gone'; return 'gone'; }
      if (!r.ok) {
        cur.streamError = 'event stream: HTTP ' + r.status + '; retrying';
        await new Promise((res) => setTimeout(res, pause));
        pause = Math.min(pause * 2, 30000);
        continue;
      }
      pause = 1000;
      cur.streamError = '';
      const reader = r.body.getReader();
      const dec = new TextDecoder();
      let buf = '';
      for (;;) {
        // The server sends a keep-alive every 15 s: a stream silent for
        // longer is a connection gone half-open (a laptop asleep, a
        // proxy), read for ever. Given up, and subscribed again.
        let timer;
        const silence = new Promise((res) => { timer = setTimeout(() => res(null), app.streamSilenceMs); });
        const got = await Promise.race([reader.read(), silence]);
        clearTimeout(timer);
        if (!got) {
          reader.cancel().catch(() => {});
          cur.streamError = 'event stream silent; reconnecting';
          break;
        }
        const { value, done } = got;
        if (done) break;
        buf += dec.decode(value, { stream: true }).replace(/\r\n/g, '\n');
        let i;
        while ((i = buf.indexOf('\n\n')) >= 0) {
          const block = buf.slice(0, i);
          buf = buf.slice(i + 2);
          let data = '';
          for (const line of block.split('\n')) if (line.startsWith('data:')) data += line.slice(5).replace(/^ /, '');
          if (!data) continue;
          let ev;
          try { ev = JSON.parse(data); } catch (_) { continue; }
          handleEvent(cur, ev, first);
          first = false;
        }
      }
    } catch (e) {
      if (stopped()) return;
      cur.streamError = 'event stream interrupted; reconnecting';
    }
    if (!cur.ended) await new Promise((res) => setTimeout(res, 1000));
    first = true;
  }
}

function handleEvent(cur, ev, first) {
  if (app.current !== cur) return;
  if (ev.type === 'state') {
    const job = ev.job;
    onJob(cur, job);
    // On (re)connect, or a resent state after the stream fell behind (unit
    // events may be lost): whatever is rendered so far, in one fetch.
    if (job.progress.units_done > 0 && !terminal(job.state)) requestFull(cur);
    if (terminal(job.state)) { cur.ended = true; requestFull(cur); }
  } else if (ev.type === 'progress') {
    const job = app.jobs.get(cur.id);
    if (job) { job.progress = ev.progress; renderProgress(ev.progress); renderJobRow(cur.id); }
  } else if (ev.type === 'unit') {
    requestRect(cur, ev.rect);
  }
}

function requestRect(cur, r) {
  if (cur.wantFull) return;
  cur.queue.set(r.x0 + ',' + r.y0 + ',' + r.x1 + ',' + r.y1, r);
  if (cur.queue.size > MAX_QUEUED_RECTS) requestFull(cur);
  pump(cur);
}

function requestFull(cur) {
  cur.queue.clear();
  cur.wantFull = true;
  pump(cur);
}

function pump(cur) {
  while (cur.inflight < MAX_INFLIGHT && app.current === cur) {
    let rect = null;
    if (cur.wantFull) {
      // One whole image at a time: one asked for meanwhile waits for it
      // (as rectangles do), and starts when it returns. Each holds a
      // frame's memory and encoding on the server, and the slower they
      // were, the more overflowing rectangles asked for: all four slots.
      if (cur.fullsInflight > 0) return;
      cur.wantFull = false;
    } else {
      const next = cur.queue.entries().next();
      if (next.done) return;
      cur.queue.delete(next.value[0]);
      rect = next.value[1];
    }
    const seq = ++cur.seq;
    cur.inflight++;
    if (!rect) cur.fullsInflight++;
    drawImage(cur, rect, seq).finally(() => {
      cur.inflight--;
      if (!rect && --cur.fullsInflight === 0) cur.newerRects.clear();
      pump(cur);
    });
  }
}

async function drawImage(cur, rect, seq) {
  let url = '/v1/jobs/' + encodeURIComponent(cur.id) + '/image?format=png';
  if (rect) url += '&x0=' + rect.x0 + '&y0=' + rect.y0 + '&x1=' + rect.x1 + '&y1=' + rect.y1;
  try {
    const r = await api(url, { signal: cur.abort.signal, timeoutMs: IMAGE_TIMEOUT_MS });
    if (!r.ok) return;
    const bmp = await createImageBitmap(await r.blob());
    // A fetch started before the last whole image drawn holds older pixels.
    if (app.current !== cur || seq < cur.fullDrawnSeq) return;
    const ctx = $('preview').getContext('2d');
    const put = (b, x, y) => { ctx.clearRect(x, y, b.width, b.height); ctx.drawImage(b, x, y); };
    if (rect) {
      const k = rect.x0 + ',' + rect.y0 + ',' + rect.x1 + ',' + rect.y1;
      // Two fetches of one rectangle (a tile's next pass merged while its
      // last was on its way) can come back out of order: the older is not
      // drawn over the newer.
      if ((cur.rectSeq.get(k) || 0) > seq) return;
      cur.rectSeq.set(k, seq);
      put(bmp, rect.x0, rect.y0);
      // Kept while a whole image is on its way: it may be older than this.
      // (The latest per rectangle, in the order they were fetched.)
      if (cur.fullsInflight > 0) {
        cur.newerRects.delete(k);
        cur.newerRects.set(k, { seq, bmp, x: rect.x0, y: rect.y0 });
      }
    } else {
      put(bmp, 0, 0);
      cur.fullDrawnSeq = seq;
      // Rectangles fetched after this image was asked for hold newer
      // pixels than it: drawn again over it.
      for (const [k, d] of cur.newerRects) if (d.seq <= seq) cur.newerRects.delete(k);
      for (const d of cur.newerRects.values()) put(d.bmp, d.x, d.y);
    }
    cur.drawn = (cur.drawn || 0) + 1;
  } catch (_) {
    // Aborted or unreachable: the next event or the final fetch redraws.
  }
}

async function download(format) {
  const cur = app.current;
  if (!cur) return;
  const job = app.jobs.get(cur.id);
  const r = await api('/v1/jobs/' + encodeURIComponent(cur.id) + '/image?format=' + format);
  if (!r.ok) return;
  const url = URL.createObjectURL(await r.blob());
  const a = el('a', { href: url, download: ((job && job.name) || cur.id) + '.' + format });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

// ------------------------------------------------------------ workers

// Polls one at a time: a tick that finds the last poll still waiting (on a
// slow coordinator, or on the token dialog after a 401) skips, so requests
// neither pile up behind the dialog nor land out of order. Each request
// gives up after 15 s (POLL): one that never settles (a half-open
// connection after a laptop's sleep) would stop the polling for good.
function oneAtATime(fn) {
  let running = null;
  return () => {
    if (!running) running = fn().finally(() => { running = null; });
    return running;
  };
}

const pollJobs = oneAtATime(refreshJobs);
const pollWorkers = oneAtATime(refreshWorkers);

async function refreshWorkers() {
  try {
    const r = await apiJson('/v1/workers', POLL);
    if (!r.ok || !r.body) return;
    const ws = r.body.workers;
    $('workers-empty').hidden = ws.length > 0;
    $('worker-rows').replaceChildren(...ws.map((w) => el('tr', { 'data-worker': w.id },
      el('td', { title: w.id }, w.name || w.id),
      el('td', {}, el('span', { class: 'state ' + w.state }, w.state)),
      el('td', {}, w.current.length ? w.current.map((u) => {
        const j = app.jobs.get(u.job_id);
        return ((j && j.name) || u.job_id) + ' #' + u.unit + ' [' + u.rect.x0 + ',' + u.rect.y0 + '–' + u.rect.x1 + ',' + u.rect.y1 + ')';
      }).join('; ') : '–'),
      el('td', {}, String(w.units_done)),
      el('td', {}, w.samples_per_second == null ? '–' : fmtCount(w.samples_per_second)),
      el('td', {}, fmtSeconds(w.last_seen_seconds) + ' ago'))));
  } catch (_) { /* shown by the job poll */ }
}

// ------------------------------------------------------------ start

function start() {
  $('token-form').addEventListener('submit', (ev) => {
    ev.preventDefault();
    app.token = $('token-input').value.trim();
    sessionStorage.setItem(TOKEN_KEY, app.token);
    $('token-input').value = '';
    $('token-dialog').hidden = true;
    const w = app.tokenWaiters.splice(0);
    for (const f of w) f();
  });
  $('token-btn').addEventListener('click', () => { askToken(); });
  $('scene-select').addEventListener('change', pickScene);
  $('scene-text').addEventListener('input', () => renderGutter(0));
  $('scene-text').addEventListener('scroll', () => { $('gutter').scrollTop = $('scene-text').scrollTop; });
  $('submit-form').addEventListener('submit', submitJob);
  $('job-cancel').addEventListener('click', () => { if (app.current) cancelJob(app.current.id); });
  document.addEventListener('visibilitychange', onVisibility);
  for (const b of document.querySelectorAll('.downloads button[data-format]')) {
    b.addEventListener('click', () => download(b.dataset.format));
  }
  renderGutter(0);
  Promise.all([loadScenes(), pollJobs(), pollWorkers()]).then(() => {
    const m = location.hash.match(/^#job\/(.+)$/);
    // A malformed link (`#job/%E0%A4%A`) opens nothing, and the page still starts.
    let id = null;
    try { id = m && decodeURIComponent(m[1]); } catch (e) { id = null; }
    if (id && app.jobs.has(id)) openJob(id);
    app.ready = true;
  });
  setInterval(pollJobs, 2000);
  setInterval(pollWorkers, 2000);
  // A queued job's waiting time ticks between polls.
  setInterval(() => { const c = app.current && app.jobs.get(app.current.id); if (c && !terminal(c.state)) renderJobView(c); }, 1000);
}

start();
