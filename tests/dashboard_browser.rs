//! The dashboard in a real headless Chromium, driven over the DevTools
//! protocol: a coordinator with both tokens and an in-process worker on
//! 127.0.0.1:0; the page asks for the client token, a broken scene shows
//! its line, a bundled scene is submitted through the form, the preview
//! canvas fills in from unit events, the progress bar reaches 100 %, and a
//! screenshot is saved under the target folder (`CARGO_TARGET_TMPDIR`), or to
//! the path in `PORTALFARM_SCREENSHOT`: the README's picture is refreshed on
//! purpose with `PORTALFARM_SCREENSHOT=src/farm/dashboard/screenshot.png`, so a
//! test run never rewrites a file in the source tree.
//! Then, on a second coordinator with no worker, a job queued behind a
//! hundred newer ones keeps its row, and its Cancel cancels it (only it).
//!
//! Without a `chromium` on PATH (or `PORTALFARM_CHROMIUM`) the test skips
//! with a message, unless `PORTALFARM_REQUIRE_BROWSER=1` (as set by
//! `.ci/browser-checks.sh`, which installs Debian's chromium), where it fails.
//! Every wait is bounded; the browser is killed when the test ends.

mod farm_support;

use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use farm_support::Server;
use portalfarm::farm::worker::{self, WorkerConfig};
use serde_json::{Value, json};
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

const CLIENT_TOKEN: &str = "dash-client-token";
const WORKER_TOKEN: &str = "dash-worker-token";

fn find_chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("PORTALFARM_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    for dir in std::env::split_paths(&path) {
        for name in [
            "chromium",
            "chromium-browser",
            "google-chrome",
            "google-chrome-stable",
        ] {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

/// The browser process; killed on drop, whatever happens.
struct Browser {
    child: Child,
    _profile: tempfile::TempDir,
    ws_url: String,
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Browser {
    fn launch(exe: &Path) -> Browser {
        let profile = tempfile::tempdir().expect("profile dir");
        let mut child = Command::new(exe)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-dev-shm-usage",
                "--disable-quic",
                "--no-first-run",
                "--no-default-browser-check",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--disable-extensions",
                "--mute-audio",
                "--hide-scrollbars",
                "--window-size=1400,1000",
                "--remote-debugging-address=127.0.0.1",
                "--remote-debugging-port=0",
            ])
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg("about:blank")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start chromium");
        let stderr = child.stderr.take().expect("stderr");
        let (tx, rx) = mpsc::channel::<String>();
        std::thread::spawn(move || {
            let mut tx = Some(tx);
            for line in BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                if let Some(i) = line.find("ws://") {
                    if let Some(t) = tx.take() {
                        let _ = t.send(line[i..].trim().to_string());
                    }
                } else if std::env::var_os("PORTALFARM_BROWSER_LOG").is_some() {
                    eprintln!("chromium: {line}");
                }
            }
        });
        let ws_url = match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(u) => u,
            Err(_) => {
                let _ = child.kill();
                panic!("chromium printed no DevTools address within 30 s");
            }
        };
        Browser {
            child,
            _profile: profile,
            ws_url,
        }
    }
}

/// A DevTools protocol connection to one target.
struct Cdp {
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
    next: u64,
}

impl Cdp {
    fn connect(url: &str) -> Cdp {
        let (ws, _) = tungstenite::connect(url).expect("DevTools websocket");
        if let MaybeTlsStream::Plain(s) = ws.get_ref() {
            s.set_read_timeout(Some(Duration::from_secs(30)))
                .expect("read timeout");
        }
        Cdp { ws, next: 1 }
    }

    fn call(&mut self, method: &str, params: Value) -> Value {
        let id = self.next;
        self.next += 1;
        let msg = json!({"id": id, "method": method, "params": params});
        self.ws
            .send(Message::text(msg.to_string()))
            .expect("send to chromium");
        loop {
            let m = self.ws.read().expect("read from chromium");
            let Message::Text(t) = m else { continue };
            let v: Value = serde_json::from_str(t.as_str()).expect("DevTools JSON");
            if v["id"].as_u64() != Some(id) {
                continue; // an event
            }
            if !v["error"].is_null() {
                panic!("{method}: {}", v["error"]);
            }
            return v["result"].clone();
        }
    }

    /// Evaluates `expr` in the page (promises awaited) and returns its value.
    fn eval(&mut self, expr: &str) -> Value {
        let r = self.call(
            "Runtime.evaluate",
            json!({"expression": expr, "awaitPromise": true, "returnByValue": true}),
        );
        if !r["exceptionDetails"].is_null() {
            panic!("page threw evaluating {expr}: {}", r["exceptionDetails"]);
        }
        r["result"]["value"].clone()
    }

    /// Polls `expr` until it is truthy; panics after `limit`.
    fn wait_for(&mut self, what: &str, expr: &str, limit: Duration) -> Value {
        let t0 = Instant::now();
        loop {
            let v = self.eval(expr);
            let truthy = match &v {
                Value::Null => false,
                Value::Bool(b) => *b,
                Value::Number(n) => n.as_f64().is_some_and(|f| f != 0.0),
                Value::String(s) => !s.is_empty(),
                _ => true,
            };
            if truthy {
                return v;
            }
            if t0.elapsed() > limit {
                let state = self.eval(
                    "JSON.stringify({state: document.getElementById('job-state')?.textContent, \
                     pct: document.getElementById('job-pct')?.textContent, \
                     err: document.getElementById('scene-error')?.textContent, \
                     status: document.getElementById('submit-status')?.textContent, \
                     conn: document.getElementById('conn')?.textContent, \
                     dialog: !document.getElementById('token-dialog')?.hidden, \
                     options: document.querySelectorAll('#scene-select option').length, \
                     ready: !!(window.portalfarm && window.portalfarm.ready)})",
                );
                panic!("timed out after {limit:?} waiting for {what}; page: {state}");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| -> Option<u32> {
        Some(match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return None,
        } as u32)
    };
    let mut out = Vec::with_capacity(s.len() * 3 / 4);
    let (mut acc, mut bits) = (0u32, 0u32);
    for c in s.bytes().filter_map(val) {
        acc = (acc << 6) | c;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
        }
    }
    out
}

const OPAQUE_PIXELS: &str = "(() => { const c = document.getElementById('preview'); \
    if (c.width < 2) return 0; \
    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; \
    let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n; })()";

fn drive(browser_ws: &str, dashboard: &str, shot: &Path, backlog: &Backlog) {
    let long = Duration::from_secs(120);
    let short = Duration::from_secs(20);
    // A fresh page target, then a connection to it.
    let mut b = Cdp::connect(browser_ws);
    let target = b.call("Target.createTarget", json!({"url": "about:blank"}));
    let id = target["targetId"].as_str().expect("targetId").to_string();
    let host = browser_ws
        .trim_start_matches("ws://")
        .split('/')
        .next()
        .expect("host:port");
    let mut p = Cdp::connect(&format!("ws://{host}/devtools/page/{id}"));
    p.call(
        "Emulation.setDeviceMetricsOverride",
        json!({"width": 1400, "height": 1000, "deviceScaleFactor": 1, "mobile": false}),
    );
    p.call("Page.navigate", json!({"url": dashboard}));

    // The API answers 401: the page asks for the client token, once.
    p.wait_for(
        "the token dialog",
        "document.readyState === 'complete' && !document.getElementById('token-dialog').hidden",
        short,
    );
    // Two poll ticks with the dialog open: each poll waits for the token
    // and the next tick skips, so the list and the workers meet one 401
    // each, not one per tick (they piled up and all fired on the token).
    std::thread::sleep(Duration::from_millis(4500));
    p.eval(&format!(
        "document.getElementById('token-input').value = '{CLIENT_TOKEN}'; \
         document.getElementById('token-form').requestSubmit(); true"
    ));
    p.wait_for(
        "the bundled scenes",
        "window.portalfarm && window.portalfarm.ready && \
         document.querySelectorAll('#scene-select option').length > 2",
        short,
    );
    let refused = p.eval(
        "['/v1/jobs', '/v1/workers'].map((path) => performance.getEntriesByType('resource') \
           .filter((e) => new URL(e.name).pathname === path && e.responseStatus === 401).length)",
    );
    assert_eq!(
        refused,
        json!([1, 1]),
        "401s of the job list and the workers"
    );
    let kept = p.eval("sessionStorage.getItem('portalfarm.clientToken')");
    assert_eq!(kept, json!(CLIENT_TOKEN), "token kept in sessionStorage");
    let local = p.eval("localStorage.length");
    assert_eq!(local, json!(0), "nothing in localStorage");
    // A request sent before the token was given, whose 401 comes back
    // after: it tries the token given meanwhile, and the dialog stays shut
    // (it came back and held the scene list, waiting for a second token).
    let late = p.eval(&format!(
        "(async () => {{ const a = window.portalfarm; a.token = null; \
           const r = api('/v1/scenes'); a.token = '{CLIENT_TOKEN}'; \
           const asked = new Promise((ok) => setTimeout(() => ok('asked again'), 5000)); \
           const v = await Promise.race([r.then((x) => x.status), asked]); \
           return [v, document.getElementById('token-dialog').hidden]; }})()"
    ));
    assert_eq!(late, json!([200, true]), "a 401 that crossed the token");
    // A scene list whose fetch fails (a coordinator restarting as the page
    // loads) is asked again: the list stayed empty until a reload. When it
    // comes, a scene typed meanwhile stays.
    let options = p.eval("document.querySelectorAll('#scene-select option').length");
    p.eval(
        "(() => { const sel = document.getElementById('scene-select'); \
           sel.replaceChildren(sel.options[0]); \
           document.getElementById('scene-text').value = 'typed meanwhile'; \
           const real = window.fetch; let failed = 0; \
           window.fetch = (u, o) => String(u).endsWith('/v1/scenes') && failed++ === 0 \
             ? Promise.reject(new TypeError('Failed to fetch')) : real(u, o); \
           loadScenes(); return true; })()",
    );
    p.wait_for(
        "the scene list, asked again after a failed fetch",
        &format!("document.querySelectorAll('#scene-select option').length === {options}"),
        short,
    );
    let typed = p.eval("document.getElementById('scene-text').value");
    assert_eq!(
        typed,
        json!("typed meanwhile"),
        "a late list replaced the scene typed"
    );

    // A broken scene: the error names its line beside the text.
    p.eval(
        "{ const s = document.getElementById('scene-select'); s.value = ''; \
         s.dispatchEvent(new Event('change')); \
         document.getElementById('scene-text').value = \
           'camera 0 1 5  0 1 0  0 1 0  45\\nsphere 0 1 0 1 nosuchmaterial\\n'; \
         document.getElementById('submit-btn').click(); true; }",
    );
    let line = p.wait_for(
        "the scene error",
        "!document.getElementById('scene-error').hidden && \
         document.getElementById('scene-error').dataset.line",
        short,
    );
    assert_eq!(line, json!("2"), "error on line 2");
    let gutter = p.eval("document.querySelector('#gutter .bad')?.textContent");
    assert_eq!(gutter, json!("2"), "line 2 marked in the gutter");

    // A bundled scene through the form.
    p.eval(
        "{ const s = document.getElementById('scene-select'); s.value = 'hallway'; \
         s.dispatchEvent(new Event('change')); \
         const set = (id, v) => { document.getElementById(id).value = v; }; \
         set('f-name', 'browser-test hallway'); set('f-width', '320'); set('f-height', '240'); \
         set('f-spp', '16'); set('f-spass', '4'); set('f-tile', '32'); \
         set('f-integrator', 'path'); set('f-portal', 'mis'); \
         document.getElementById('submit-btn').click(); true; }",
    );
    p.wait_for(
        "the job view",
        "!document.getElementById('job-view').hidden && \
         document.getElementById('scene-error').hidden",
        short,
    );
    let partial = p.wait_for("rendered pixels in the preview", OPAQUE_PIXELS, long);
    eprintln!("first rendered pixels on the canvas: {partial}");
    p.wait_for(
        "the progress bar at 100 %",
        "document.getElementById('job-bar-samples').getAttribute('aria-valuenow') === '100' && \
         document.getElementById('job-state').textContent === 'completed'",
        long,
    );
    // The final whole image lands: every pixel rendered.
    p.wait_for(
        "every pixel in the preview",
        &format!("{OPAQUE_PIXELS} === 320 * 240"),
        short,
    );
    let units = p.eval("document.getElementById('job-units').textContent");
    assert_eq!(units, json!("320/320"));
    p.wait_for(
        "the job row at 100 %",
        "[...document.querySelectorAll('#job-rows tr')].some(r => \
           r.textContent.includes('browser-test hallway') && r.textContent.includes('100 % samples') \
           && r.textContent.includes('completed'))",
        short,
    );
    p.wait_for(
        "the worker in the workers view",
        "[...document.querySelectorAll('#worker-rows tr')].some(r => \
           r.textContent.includes('browser-worker') && r.textContent.includes('idle') && \
           [...r.cells].some(c => c.textContent === '320'))",
        short,
    );
    let rendered_by = p.eval("document.getElementById('job-workers').textContent");
    assert!(
        rendered_by
            .as_str()
            .is_some_and(|t| t.contains("browser-worker") && t.contains("320 units")),
        "{rendered_by}"
    );
    // The live view fetched rectangles, not the whole image per event.
    let fetches = p.eval(
        "(() => { const e = performance.getEntriesByType('resource').map(e => e.name) \
           .filter(n => n.includes('/image')); \
           return {whole: e.filter(n => !n.includes('x0=')).length, \
                   rects: e.filter(n => n.includes('x0=')).length}; })()",
    );
    eprintln!("image fetches: {fetches}");
    // Whole fetches happen on selecting the job, at its end, and when more
    // than MAX_QUEUED_RECTS (48, app.js) rectangles queue up because the
    // browser falls behind (a loaded machine): at most one per 49 units.
    let whole = fetches["whole"].as_u64().unwrap_or(u64::MAX);
    let rects = fetches["rects"].as_u64().unwrap_or(0);
    assert!(whole <= 2 + 320 / 49, "whole-image fetches: {fetches}");
    assert!(rects > 4 * whole, "rectangles, not whole images: {fetches}");

    let shot_png = p.call(
        "Page.captureScreenshot",
        json!({"format": "png", "captureBeyondViewport": false}),
    );
    let bytes = base64_decode(shot_png["data"].as_str().expect("screenshot data"));
    assert!(bytes.starts_with(b"\x89PNG"), "a PNG screenshot");
    if let Some(dir) = shot.parent() {
        std::fs::create_dir_all(dir).expect("screenshot folder");
    }
    std::fs::write(shot, &bytes).expect("write screenshot");
    eprintln!("screenshot: {} ({} bytes)", shot.display(), bytes.len());

    // A malformed link to a job opens none, and the page still starts: the
    // decode threw inside start-up, which then never became ready.
    p.eval("location.hash = '#job/%E0%A4%A'; location.reload(); true");
    p.wait_for(
        "the page started from a malformed job link",
        "performance.getEntriesByType('navigation')[0].type === 'reload' && \
         window.portalfarm && window.portalfarm.ready",
        short,
    );

    // A coordinator without workers and a job queued behind a hundred
    // newer ones: its row is there, and its Cancel cancels it.
    p.call("Page.navigate", json!({"url": backlog.url}));
    let rows = p.wait_for(
        "every queued job in the list",
        &format!(
            "window.portalfarm && window.portalfarm.ready && \
             document.querySelectorAll('#job-rows tr').length === {} && \
             document.querySelectorAll('#job-rows tr').length",
            BACKLOG_NEWER + 1
        ),
        short,
    );
    eprintln!("job rows with a backlog: {rows}");
    // Rows are built once and kept while what they show stays (their
    // elapsed time is set in place): every event and poll rebuilt every row,
    // which froze the page with a thousand jobs listed.
    p.eval(
        "{ const r = document.querySelector('#job-rows tr'); r.dataset.probe = r.dataset.job; \
           window.probeElapsed = r.cells[3].textContent; true; }",
    );
    let old = &backlog.oldest;
    p.eval(&format!(
        "document.querySelector('#job-rows tr[data-job=\"{old}\"] button[data-cancel=\"{old}\"]').click(); true"
    ));
    p.wait_for(
        "the oldest job's row canceled",
        &format!(
            "[...document.querySelectorAll('#job-rows tr[data-job=\"{old}\"]')].some(r => \
               r.textContent.includes('canceled'))"
        ),
        short,
    );
    p.wait_for(
        "the newest job's row kept through polls, its elapsed time ticking",
        "(() => { const r = document.querySelector('#job-rows tr[data-probe]'); \
           return !!r && r === document.querySelector('#job-rows tr') && \
             r.dataset.probe === r.dataset.job && r.cells[3].textContent !== window.probeElapsed; })()",
        short,
    );

    // A stalled event stream (a stub that never sends a byte, as a
    // half-open connection) is given up and subscribed again; and an end
    // the poll sees first shows in the job view: a job canceled behind the
    // page's back read "queued" for ever.
    let mid = &backlog.middle;
    p.eval(&format!(
        "{{ window.realFetch = window.fetch; window.eventsAsked = 0; \
           portalfarm.streamSilenceMs = 500; \
           window.fetch = (u, o) => String(u).includes('/events') \
             ? (window.eventsAsked++, window.lastEventsSignal = o && o.signal, \
                Promise.resolve(new Response(new ReadableStream({{}})))) \
             : window.realFetch(u, o); \
           openJob('{mid}'); true; }}"
    ));
    p.wait_for(
        "the job view open on a queued job",
        "document.getElementById('job-state').textContent === 'queued'",
        short,
    );
    p.wait_for(
        "a silent event stream subscribed again",
        "window.eventsAsked >= 2",
        short,
    );
    // A hidden tab lets its stream go (a browser gives one host six
    // connections, and six tabs with a job open held them all), and
    // subscribes again when shown.
    let visible = |p: &mut Cdp, hidden: bool| {
        p.eval(&format!(
            "{{ Object.defineProperty(document, 'hidden', {{configurable: true, get: () => {hidden}}}); \
               document.dispatchEvent(new Event('visibilitychange')); true; }}"
        ));
    };
    visible(&mut p, true);
    p.wait_for(
        "the hidden tab's stream let go",
        "window.lastEventsSignal.aborted",
        short,
    );
    // (Past a silence and a pause: 1.5 s, the next subscription's time.)
    let asked = p.eval("new Promise((r) => setTimeout(() => r(window.eventsAsked), 600))");
    let later = p.eval("new Promise((r) => setTimeout(() => r(window.eventsAsked), 2500))");
    assert_eq!(asked, later, "a subscription while hidden");
    visible(&mut p, false);
    p.wait_for(
        "a stream again once shown",
        &format!("window.eventsAsked > {asked} && !window.lastEventsSignal.aborted"),
        short,
    );
    // A poll of the open job keeps what only polls bring (its priority,
    // timings, workers) beside live progress fresher than its own: the
    // whole poll was dropped then, so those lagged while units merged.
    p.eval(&format!(
        "{{ const j = portalfarm.jobs.get('{mid}'); j.priority = 12345; \
           j.progress.samples_done = 1e15; true; }}"
    ));
    p.wait_for(
        "a poll's priority beside the live progress",
        &format!(
            "(() => {{ const j = portalfarm.jobs.get('{mid}'); \
               return j.priority !== 12345 && j.progress.samples_done === 1e15; }})()"
        ),
        short,
    );
    p.eval(&format!(
        "window.realFetch('/v1/jobs/{mid}', {{method: 'DELETE'}}); true"
    ));
    p.wait_for(
        "the job view canceled without its event stream",
        "document.getElementById('job-state').textContent === 'canceled' && \
         portalfarm.current.ended",
        short,
    );

    // One whole-image fetch at a time, however many rectangles overflow
    // the queue while it is slow: each overflow started another, until all
    // four slots held whole images. (Units arrive in bursts for 3 s; a
    // whole image takes 2 s, a rectangle 50 ms, both answered 503.)
    let most = p.eval(
        "new Promise((done) => { \
           window.fullNow = 0; window.fullMax = 0; \
           const f = window.fetch; \
           const later = (ms) => new Promise((res) => setTimeout(() => res(new Response('', {status: 503})), ms)); \
           window.fetch = (u, o) => { const s = String(u); \
             if (!s.includes('/image')) return f(u, o); \
             if (s.includes('x0=')) return later(50); \
             window.fullMax = Math.max(window.fullMax, ++window.fullNow); \
             return later(2000).then((r) => { window.fullNow--; return r; }); }; \
           (async () => { \
             for (let i = 0; i < 3000; i++) { \
               handleEvent(portalfarm.current, {type: 'unit', rect: {x0: i % 8, y0: i >> 3, x1: i % 8 + 1, y1: (i >> 3) + 1}}); \
               if (i % 20 === 19) await new Promise((r) => setTimeout(r, 20)); } \
             const idle = () => portalfarm.current.inflight === 0 ? done(window.fullMax) : setTimeout(idle, 50); \
             idle(); })(); })",
    );
    assert_eq!(most, json!(1), "whole-image fetches at once");

    // Two fetches of one rectangle that come back out of order: the
    // newer (blue, answered at once) stays, not the older (red, 600 ms).
    let pixel = p.eval(
        "new Promise((done) => { \
           const png = (color) => { const c = new OffscreenCanvas(1, 1); const g = c.getContext('2d'); \
             g.fillStyle = color; g.fillRect(0, 0, 1, 1); return c.convertToBlob(); }; \
           let n = 0; \
           window.fetch = (u, o) => { const s = String(u); \
             if (!s.includes('/image')) return window.realFetch(u, o); \
             if (!s.includes('x0=')) return Promise.resolve(new Response('', {status: 503})); \
             const first = n++ === 0; \
             return png(first ? '#ff0000' : '#0000ff').then((b) => \
               new Promise((res) => setTimeout(() => res(new Response(b)), first ? 600 : 0))); }; \
           const cur = portalfarm.current; \
           const unit = () => handleEvent(cur, {type: 'unit', rect: {x0: 0, y0: 0, x1: 1, y1: 1}}); \
           unit(); setTimeout(unit, 100); \
           const idle = () => n === 2 && cur.inflight === 0 \
             ? done(Array.from(document.getElementById('preview').getContext('2d').getImageData(0, 0, 1, 1).data)) \
             : setTimeout(idle, 50); \
           setTimeout(idle, 200); })",
    );
    assert_eq!(pixel, json!([0, 0, 255, 255]), "the newer fetch's pixel");
    let _ = b.call("Target.closeTarget", json!({"targetId": id}));
}

/// Jobs queued after the oldest one, more than the dashboard's newest page.
const BACKLOG_NEWER: usize = 100;

/// A coordinator with `BACKLOG_NEWER + 1` queued jobs and no worker.
struct Backlog {
    url: String,
    oldest: String,
    /// Halfway down the list: canceled behind the page's back.
    middle: String,
}

async fn queue_backlog(s: &Server) -> Backlog {
    let c = farm_support::http();
    let (mut oldest, mut middle) = (None, None);
    for k in 0..=BACKLOG_NEWER {
        let r = c
            .post(format!("{}/v1/jobs", s.url))
            .json(
                &json!({"scene": farm_support::SCENE, "settings": farm_support::small(),
                          "name": format!("backlog-{k}")}),
            )
            .send()
            .await
            .expect("submit");
        assert_eq!(r.status(), 201, "backlog job {k}");
        let job: Value = r.json().await.expect("job");
        let id = job["id"].as_str().expect("id").to_string();
        if k == BACKLOG_NEWER / 2 {
            middle = Some(id.clone());
        }
        oldest.get_or_insert(id);
    }
    Backlog {
        url: format!("{}/", s.url),
        oldest: oldest.expect("a job"),
        middle: middle.expect("a job"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn dashboard_renders_a_submitted_scene_live() {
    let Some(exe) = find_chromium() else {
        if std::env::var_os("PORTALFARM_REQUIRE_BROWSER").is_some() {
            panic!("no chromium found and PORTALFARM_REQUIRE_BROWSER is set");
        }
        eprintln!(
            "SKIPPED dashboard_renders_a_submitted_scene_live: no chromium on PATH \
             (apt-get install chromium, or run .ci/browser-checks.sh)"
        );
        return;
    };
    let t0 = Instant::now();
    let s = Server::start(|c| {
        c.client_token = Some(CLIENT_TOKEN.into());
        c.worker_token = Some(WORKER_TOKEN.into());
    })
    .await;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let w = tokio::spawn(worker::run(
        WorkerConfig {
            coordinator: s.url.clone(),
            token: Some(WORKER_TOKEN.into()),
            threads: 2,
            name: "browser-worker".into(),
            ca_cert: None,
            connect_to: None,
        },
        async move {
            let _ = stop_rx.await;
        },
    ));
    let shot = std::env::var_os("PORTALFARM_SCREENSHOT")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_TARGET_TMPDIR")).join("dashboard-screenshot.png"));
    let idle = Server::start(|_| {}).await;
    let backlog = queue_backlog(&idle).await;
    let url = format!("{}/", s.url);
    let (oldest, middle) = (backlog.oldest.clone(), backlog.middle.clone());
    let driven = tokio::task::spawn_blocking(move || {
        let browser = Browser::launch(&exe);
        drive(&browser.ws_url, &url, &shot, &backlog);
        drop(browser);
    })
    .await;
    let _ = stop_tx.send(());
    let _ = w.await;
    s.stop().await;
    if driven.is_ok() {
        let c = farm_support::http();
        let list: Value = c
            .get(format!("{}/v1/jobs?state=canceled", idle.url))
            .send()
            .await
            .expect("list")
            .json()
            .await
            .expect("job list");
        let canceled: Vec<&str> = list["jobs"]
            .as_array()
            .expect("jobs")
            .iter()
            .filter_map(|j| j["id"].as_str())
            .collect();
        // (Newest first.)
        assert_eq!(
            canceled,
            [middle.as_str(), oldest.as_str()],
            "only the oldest job canceled by its row, the middle one by hand"
        );
    }
    idle.stop().await;
    if let Err(e) = driven {
        std::panic::resume_unwind(e.into_panic());
    }
    eprintln!("browser test took {:.1} s", t0.elapsed().as_secs_f64());
}
