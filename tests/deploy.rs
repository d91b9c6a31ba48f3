//! The deployment files (docker/Dockerfile, docker/compose.yaml,
//! docker/k8s/) start the real binary: for each role they define, the test
//! runs `portalfarm` with exactly the command line and environment they
//! give (the image's ENTRYPOINT, CMD and ENV included), swapping only the
//! data folder for a temp dir, port 8080 for a free port (still on 0.0.0.0,
//! so the tokens they give must be accepted) and the coordinator's host
//! name for 127.0.0.1. The coordinator must answer its health endpoints and
//! probes, a worker must register and render a job, and both must exit
//! cleanly on SIGTERM. Consistency the engines would only find at deploy
//! time (selectors, port names, volume paths, the HPA target, the
//! kustomization's resource list) is checked on the way.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use serde_json::json;
use serde_norway::Value;

const BIN: &str = env!("CARGO_BIN_EXE_portalfarm");
/// The health probe's name in the image, and its source in the repository.
const PROBE_IN_IMAGE: &str = "portalfarm-healthcheck";
const PROBE_SOURCE: &str = "docker/healthcheck.sh";

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(repo().join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

type Env = BTreeMap<String, String>;

// ---------------------------------------------------------------- YAML --

fn yaml(rel: &str) -> Vec<Value> {
    let text = read(rel);
    let mut docs = Vec::new();
    for doc in serde_norway::Deserializer::from_str(&text) {
        let mut v: Value =
            serde::Deserialize::deserialize(doc).unwrap_or_else(|e| panic!("{rel}: not YAML: {e}"));
        v.apply_merge()
            .unwrap_or_else(|e| panic!("{rel}: merge keys: {e}"));
        if !v.is_null() {
            docs.push(v);
        }
    }
    docs
}

/// `v[a][b]...`, or `Null` where a step is missing.
fn at<'a>(v: &'a Value, path: &[&str]) -> &'a Value {
    static NULL: Value = Value::Null;
    let mut cur = v;
    for p in path {
        cur = match cur.get(*p) {
            Some(x) => x,
            None => return &NULL,
        };
    }
    cur
}

fn text(v: &Value, what: &str) -> String {
    match v {
        Value::String(s) => s.clone(),
        Value::Number(n) => n.to_string(),
        Value::Bool(b) => b.to_string(),
        other => panic!("{what}: expected a scalar, got {other:?}"),
    }
}

fn strings(v: &Value, what: &str) -> Vec<String> {
    match v {
        Value::Sequence(items) => items.iter().map(|i| text(i, what)).collect(),
        Value::Null => Vec::new(),
        other => panic!("{what}: expected a list (exec form), got {other:?}"),
    }
}

fn seq<'a>(v: &'a Value, what: &str) -> &'a [Value] {
    match v {
        Value::Sequence(items) => items,
        other => panic!("{what}: expected a list, got {other:?}"),
    }
}

// ----------------------------------------------------------- Dockerfile --

/// What the image's final stage gives every container.
#[derive(Debug)]
struct Image {
    entrypoint: Vec<String>,
    cmd: Vec<String>,
    env: Env,
    healthcheck: Vec<String>,
    volumes: Vec<String>,
    expose: Vec<String>,
    user: String,
}

fn json_array(s: &str, what: &str) -> Vec<String> {
    serde_json::from_str(s.trim())
        .unwrap_or_else(|e| panic!("Dockerfile {what}: not an exec-form JSON array ({e}): {s}"))
}

fn dockerfile() -> (String, Image) {
    let raw = read("docker/Dockerfile");
    // Logical lines: comments dropped, continuations joined.
    let mut lines = Vec::new();
    let mut cur = String::new();
    for line in raw.lines() {
        let t = line.trim();
        if t.starts_with('#') || (t.is_empty() && cur.is_empty()) {
            continue;
        }
        if let Some(head) = t.strip_suffix('\\') {
            cur.push_str(head);
            cur.push(' ');
        } else {
            cur.push_str(t);
            lines.push(std::mem::take(&mut cur));
        }
    }
    let last_from = lines
        .iter()
        .rposition(|l| l.to_ascii_uppercase().starts_with("FROM "))
        .expect("Dockerfile has a FROM");
    let mut img = Image {
        entrypoint: Vec::new(),
        cmd: Vec::new(),
        env: Env::new(),
        healthcheck: Vec::new(),
        volumes: Vec::new(),
        expose: Vec::new(),
        user: String::new(),
    };
    for l in &lines[last_from + 1..] {
        let (inst, rest) = l.split_once(char::is_whitespace).unwrap_or((l, ""));
        let rest = rest.trim();
        match inst.to_ascii_uppercase().as_str() {
            "ENTRYPOINT" => img.entrypoint = json_array(rest, "ENTRYPOINT"),
            "CMD" => img.cmd = json_array(rest, "CMD"),
            "VOLUME" => img.volumes = json_array(rest, "VOLUME"),
            "EXPOSE" => img.expose = rest.split_whitespace().map(String::from).collect(),
            "USER" => img.user = rest.to_string(),
            "ENV" => {
                for pair in rest.split_whitespace() {
                    let (k, v) = pair
                        .split_once('=')
                        .unwrap_or_else(|| panic!("Dockerfile ENV: use KEY=value: {pair}"));
                    img.env
                        .insert(k.to_string(), v.trim_matches('"').to_string());
                }
            }
            "HEALTHCHECK" => {
                let (_, cmd) = rest
                    .split_once("CMD ")
                    .unwrap_or_else(|| panic!("HEALTHCHECK without CMD: {rest}"));
                img.healthcheck = json_array(cmd, "HEALTHCHECK CMD");
            }
            _ => {}
        }
    }
    (raw, img)
}

// ---------------------------------------------------------- processes --

/// A child process, killed if still running when dropped.
struct Proc {
    child: Child,
    what: String,
    log: PathBuf,
    /// Its standard output (where a server prints the address it bound).
    out: PathBuf,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Proc {
    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn log(&self) -> String {
        strip_ansi(&std::fs::read_to_string(&self.log).unwrap_or_default())
    }

    /// The port the process says it listens on (`portalfarm coordinator
    /// listening on http://0.0.0.0:P`, or `serve`'s `dashboard:
    /// http://0.0.0.0:P/`), once it serves. Started on port 0, a server
    /// picks its own: a port the test found free and then handed over
    /// could be taken by another test in between.
    fn bound_port(&mut self) -> u16 {
        let t0 = Instant::now();
        loop {
            let out = std::fs::read_to_string(&self.out).unwrap_or_default();
            let port = out
                .lines()
                .filter(|l| l.contains("listening on") || l.contains("dashboard:"))
                .find_map(|l| {
                    l.trim_end()
                        .trim_end_matches('/')
                        .rsplit(':')
                        .next()?
                        .parse()
                        .ok()
                });
            if let Some(p) = port {
                return p;
            }
            self.assert_running();
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "{} never said where it listens; its output:\n{out}\nits log:\n{}",
                self.what,
                self.log()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn assert_running(&mut self) {
        if let Ok(Some(st)) = self.child.try_wait() {
            panic!("{} exited ({st}); its log:\n{}", self.what, self.log());
        }
    }

    /// SIGTERM, then the exit status within `limit`.
    fn sigterm(&mut self, limit: Duration) -> ExitStatus {
        let st = Command::new("kill")
            .args(["-TERM", &self.pid().to_string()])
            .status();
        assert!(st.is_ok_and(|s| s.success()), "kill -TERM {}", self.what);
        let t0 = Instant::now();
        loop {
            if let Ok(Some(st)) = self.child.try_wait() {
                return st;
            }
            assert!(
                t0.elapsed() < limit,
                "{} still running {limit:?} after SIGTERM; its log:\n{}",
                self.what,
                self.log()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for d in chars.by_ref() {
                if d.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

fn base_command(program: &str, env: &Env) -> Command {
    let mut c = Command::new(program);
    c.env_clear();
    for k in ["PATH", "HOME", "TMPDIR", "LANG"] {
        if let Ok(v) = std::env::var(k) {
            c.env(k, v);
        }
    }
    c.envs(env);
    c
}

/// A role's command line and environment, as the container gets them.
#[derive(Debug, Clone)]
struct Role {
    what: String,
    argv: Vec<String>,
    env: Env,
}

impl Role {
    /// Starts `argv` with `portalfarm` (the image's ENTRYPOINT) as this
    /// build's binary.
    fn spawn(&self, dir: &Path) -> Proc {
        assert_eq!(
            self.argv.first().map(String::as_str),
            Some("portalfarm"),
            "{}: the command must start with the image's portalfarm binary: {:?}",
            self.what,
            self.argv
        );
        let log = dir.join(format!("{}.log", self.what.replace([' ', '/'], "-")));
        let out = log.with_extension("out");
        let file = std::fs::File::create(&log).expect("log file");
        let out_file = std::fs::File::create(&out).expect("output file");
        let child = base_command(BIN, &self.env)
            .args(&self.argv[1..])
            .current_dir(dir)
            .stdin(Stdio::null())
            .stdout(out_file)
            .stderr(file)
            .spawn()
            .unwrap_or_else(|e| panic!("{}: spawn: {e}", self.what));
        Proc {
            child,
            what: self.what.clone(),
            log,
            out,
        }
    }

    /// Runs a probe command (`portalfarm-healthcheck ...` as in the image)
    /// with this role's environment, aimed at `target`'s process.
    fn probe(&self, cmd: &[String], target: &Proc) -> (bool, String) {
        assert_eq!(
            cmd.first().map(String::as_str),
            Some(PROBE_IN_IMAGE),
            "{}: unexpected probe {cmd:?}",
            self.what
        );
        let out = base_command("bash", &self.env)
            .arg(repo().join(PROBE_SOURCE))
            .args(&cmd[1..])
            .env("PORTALFARM_HEALTHCHECK_PID", target.pid().to_string())
            .output()
            .expect("run the health probe");
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    }

    fn assert_probe(&self, cmd: &[String], target: &Proc, healthy: bool) {
        let (ok, err) = self.probe(cmd, target);
        assert_eq!(
            ok, healthy,
            "{}: probe {cmd:?} should say {}: {err}",
            self.what, healthy
        );
    }
}

/// Replaces whole values (and `--flag=value` values) of the command line
/// and the environment.
fn substitute(role: &mut Role, subst: &[(String, String)]) {
    let swap = |s: &mut String| {
        for (from, to) in subst {
            if s == from {
                *s = to.clone();
            } else if let Some((flag, v)) = s.split_once('=')
                && flag.starts_with("--")
                && v == from
            {
                *s = format!("{flag}={to}");
            }
        }
    };
    role.argv.iter_mut().for_each(swap);
    role.env.values_mut().for_each(swap);
}

/// Starts `role`, a server whose address is `addr` (`0.0.0.0:<port>`, as
/// its deployment gives it), on a port of its own choosing; returns it
/// running and the port. `role` then names that port, so its probes aim
/// at it.
fn spawn_on_any_port(role: &mut Role, addr: &str, dir: &Path) -> (Proc, u16) {
    let any = "0.0.0.0:0".to_string();
    substitute(role, &[(addr.to_string(), any.clone())]);
    let mut p = role.spawn(dir);
    let port = p.bound_port();
    substitute(role, &[(any, format!("0.0.0.0:{port}"))]);
    (p, port)
}

// --------------------------------------------------------------- HTTP --

struct Http {
    rt: tokio::runtime::Runtime,
    client: reqwest::Client,
}

impl Http {
    fn new() -> Http {
        Http {
            rt: tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .expect("runtime"),
            client: portalfarm::farm::tls::client_builder(None)
                .expect("http client")
                .timeout(Duration::from_secs(5))
                .build()
                .expect("client"),
        }
    }

    fn send(&self, rb: reqwest::RequestBuilder) -> Option<(u16, String)> {
        self.rt.block_on(async {
            let r = rb.send().await.ok()?;
            let status = r.status().as_u16();
            Some((status, r.text().await.unwrap_or_default()))
        })
    }

    fn get(&self, url: &str, token: Option<&str>) -> Option<(u16, String)> {
        let mut rb = self.client.get(url);
        if let Some(t) = token {
            rb = rb.bearer_auth(t);
        }
        self.send(rb)
    }

    /// Polls `url` until it answers 200.
    fn wait_ok(&self, url: &str, proc: &mut Proc) {
        let t0 = Instant::now();
        loop {
            proc.assert_running();
            if let Some((200, _)) = self.get(url, None) {
                return;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(15),
                "{url} never answered 200; log of {}:\n{}",
                proc.what,
                proc.log()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Submits the small farm test scene with `token`, waits for it to
    /// complete: a worker is registered and renders.
    fn render_a_job(&self, base: &str, token: &str, procs: &mut [&mut Proc]) {
        let scene = read("tests/farm_scene.obj");
        let body = json!({
            "scene": scene,
            "settings": {"width": 24, "height": 16, "spp": 2, "tile": 8, "samples_per_pass": 1},
            "name": "deploy-test",
        });
        let url = format!("{base}/v1/jobs");
        let anon = self.send(self.client.post(&url).json(&body));
        assert_eq!(
            anon.map(|a| a.0),
            Some(401),
            "the client token from the deployment files must be required"
        );
        let (status, text) = self
            .send(self.client.post(&url).bearer_auth(token).json(&body))
            .expect("submit a job");
        assert_eq!(status, 201, "submit: {text}");
        let job: serde_json::Value = serde_json::from_str(&text).expect("job JSON");
        let id = job["id"].as_str().expect("job id").to_string();
        let t0 = Instant::now();
        loop {
            for p in procs.iter_mut() {
                p.assert_running();
            }
            let (_, text) = self
                .get(&format!("{base}/v1/jobs/{id}"), Some(token))
                .expect("job status");
            let job: serde_json::Value = serde_json::from_str(&text).expect("job JSON");
            match job["state"].as_str() {
                Some("completed") => return,
                Some("failed" | "canceled") => panic!("job ended: {text}"),
                _ => {}
            }
            let logs: Vec<String> = procs
                .iter()
                .map(|p| format!("--- {}\n{}", p.what, p.log()))
                .collect();
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "job not rendered in time: {text}\n{}",
                logs.join("\n")
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

/// `true` when the coordinator's log says a worker named `name` (any name
/// when `None`) registered.
fn registered(coordinator: &Proc, name: Option<&str>) -> bool {
    coordinator.log().lines().any(|l| {
        l.contains("worker registered") && name.is_none_or(|n| l.contains(&format!("name={n:?} ")))
    })
}

fn port_of(url: &str) -> (String, u16) {
    let rest = url
        .strip_prefix("http://")
        .unwrap_or_else(|| panic!("not an http:// URL: {url}"));
    let hostport = rest.split('/').next().unwrap_or_default();
    let (host, port) = hostport
        .rsplit_once(':')
        .unwrap_or_else(|| panic!("no port in {url}"));
    (
        host.to_string(),
        port.parse().unwrap_or_else(|_| panic!("bad port in {url}")),
    )
}

fn listen_port(addr: &str) -> u16 {
    addr.rsplit_once(':')
        .and_then(|(_, p)| p.parse().ok())
        .unwrap_or_else(|| panic!("bad listen address {addr}"))
}

/// Coordinator and worker started as `coord` and `worker` give them, with
/// the substitutions described at the top; returns both running and the
/// coordinator's base URL (on loopback).
struct Farm {
    coordinator: Proc,
    worker: Proc,
    coord_role: Role,
    worker_role: Role,
    base: String,
}

fn start_farm(
    dir: &Path,
    mut coord: Role,
    mut worker: Role,
    coordinator_url: &str,
    http: &Http,
) -> Farm {
    let addr = coord
        .env
        .get("PORTALFARM_ADDR")
        .cloned()
        .unwrap_or_else(|| {
            panic!(
                "{}: PORTALFARM_ADDR must come from the deployment",
                coord.what
            )
        });
    assert!(
        addr.starts_with("0.0.0.0:"),
        "{}: a container must listen on 0.0.0.0, not {addr}",
        coord.what
    );
    let data = dir.join(format!("data-{}", coord.what.replace([' ', '/'], "-")));
    let data_subst = [(
        coord.env["PORTALFARM_DATA"].clone(),
        data.to_string_lossy().into_owned(),
    )];
    substitute(&mut coord, &data_subst);
    substitute(&mut worker, &data_subst);
    let (mut coordinator, port) = spawn_on_any_port(&mut coord, &addr, dir);
    let base = format!("http://127.0.0.1:{port}");
    let subst = [
        (addr.clone(), format!("0.0.0.0:{port}")),
        (coordinator_url.to_string(), base.clone()),
    ];
    substitute(&mut worker, &subst);
    http.wait_ok(&format!("{base}/healthz"), &mut coordinator);
    http.wait_ok(&format!("{base}/readyz"), &mut coordinator);
    let worker_proc = worker.spawn(dir);
    Farm {
        coordinator,
        worker: worker_proc,
        coord_role: coord,
        worker_role: worker,
        base,
    }
}

fn wait_registered(farm: &mut Farm, name: Option<&str>) {
    let t0 = Instant::now();
    while !registered(&farm.coordinator, name) {
        farm.worker.assert_running();
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "worker {name:?} never registered; coordinator log:\n{}\nworker log:\n{}",
            farm.coordinator.log(),
            farm.worker.log()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn assert_clean_exit(p: &mut Proc, grace: Duration) {
    let limit = grace.min(Duration::from_secs(10));
    let st = p.sigterm(limit);
    assert!(
        st.success(),
        "{} exited with {st} on SIGTERM; its log:\n{}",
        p.what,
        p.log()
    );
}

fn duration(s: &str) -> Duration {
    let secs = s
        .strip_suffix('s')
        .and_then(|n| n.parse::<u64>().ok())
        .unwrap_or_else(|| panic!("duration in seconds like 30s: {s}"));
    Duration::from_secs(secs)
}

// ------------------------------------------------------------ Compose --

/// `docker/.env.example` as a user's `docker/.env` after they set the
/// tokens: its placeholders (which the coordinator refuses to start with)
/// replaced by two tokens of the test's own.
fn example_env() -> Env {
    let mut vars = env_file("docker/.env.example");
    for (k, fresh) in [
        ("PORTALFARM_TOKEN", "test-client-token-0123"),
        ("PORTALFARM_WORKER_TOKEN", "test-worker-token-4567"),
    ] {
        let v = vars
            .get_mut(k)
            .unwrap_or_else(|| panic!("docker/.env.example must set {k}"));
        assert!(
            v.starts_with("replace-me"),
            "docker/.env.example's {k} is a placeholder the coordinator refuses, not a usable token: {v}"
        );
        *v = fresh.into();
    }
    vars
}

fn env_file(rel: &str) -> Env {
    read(rel)
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| {
            let (k, v) = l
                .split_once('=')
                .unwrap_or_else(|| panic!("{rel}: not KEY=value: {l}"));
            (k.trim().to_string(), v.trim().to_string())
        })
        .collect()
}

/// Compose's variable interpolation: `$$`, `$VAR`, `${VAR}`,
/// `${VAR:-default}`, `${VAR-default}`, `${VAR:?error}`, `${VAR?error}`.
fn interpolate(s: &str, vars: &Env) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find('$') {
        out.push_str(&rest[..i]);
        rest = &rest[i + 1..];
        if let Some(r) = rest.strip_prefix('$') {
            out.push('$');
            rest = r;
        } else if let Some(r) = rest.strip_prefix('{') {
            let end = r.find('}').unwrap_or_else(|| panic!("unclosed ${{ in {s}"));
            let expr = &r[..end];
            rest = &r[end + 1..];
            let name_end = expr
                .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
                .unwrap_or(expr.len());
            let (name, op) = expr.split_at(name_end);
            let val = vars.get(name).map(String::as_str);
            let set_nonempty = val.is_some_and(|v| !v.is_empty());
            let v = match op {
                "" => val.unwrap_or("").to_string(),
                _ if op.starts_with(":-") => {
                    if set_nonempty {
                        val.unwrap_or("").to_string()
                    } else {
                        op[2..].to_string()
                    }
                }
                _ if op.starts_with('-') => val.map_or_else(|| op[1..].to_string(), String::from),
                _ if op.starts_with(":?") || op.starts_with('?') => {
                    let strict = op.starts_with(':');
                    if (strict && !set_nonempty) || val.is_none() {
                        panic!("compose requires {name}: {op}");
                    }
                    val.unwrap_or("").to_string()
                }
                _ => panic!("unsupported interpolation ${{{expr}}}"),
            };
            out.push_str(&v);
        } else {
            let end = rest
                .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
                .unwrap_or(rest.len());
            out.push_str(vars.get(&rest[..end]).map_or("", String::as_str));
            rest = &rest[end..];
        }
    }
    out.push_str(rest);
    out
}

fn interpolate_tree(v: &mut Value, vars: &Env) {
    match v {
        Value::String(s) => *s = interpolate(s, vars),
        Value::Sequence(items) => items.iter_mut().for_each(|i| interpolate_tree(i, vars)),
        Value::Mapping(m) => {
            for (_, x) in m.iter_mut() {
                interpolate_tree(x, vars);
            }
        }
        _ => {}
    }
}

fn compose_env(svc: &Value, what: &str) -> Env {
    match at(svc, &["environment"]) {
        Value::Mapping(m) => m
            .iter()
            .map(|(k, v)| (text(k, what), text(v, what)))
            .collect(),
        Value::Sequence(items) => items
            .iter()
            .map(|i| {
                let kv = text(i, what);
                let (k, v) = kv
                    .split_once('=')
                    .unwrap_or_else(|| panic!("{what}: environment item without =: {kv}"));
                (k.to_string(), v.to_string())
            })
            .collect(),
        Value::Null => Env::new(),
        other => panic!("{what}: environment: {other:?}"),
    }
}

/// A compose service's container command and environment over the image.
fn compose_role(name: &str, svc: &Value, img: &Image) -> Role {
    let what = format!("compose {name}");
    assert!(
        at(svc, &["env_file"]).is_null(),
        "{what}: env_file is not modelled by this test"
    );
    let entrypoint = match at(svc, &["entrypoint"]) {
        Value::Null => img.entrypoint.clone(),
        v => strings(v, &what),
    };
    let cmd = match at(svc, &["command"]) {
        Value::Null => img.cmd.clone(),
        v => strings(v, &what),
    };
    let mut env = img.env.clone();
    env.extend(compose_env(svc, &what));
    Role {
        what,
        argv: entrypoint.into_iter().chain(cmd).collect(),
        env,
    }
}

/// Top-level repository entries the crate's build reads: the manifest, the
/// sources, `build.rs` if there is one, and whatever `include_str!` /
/// `include_bytes!` under src/ reach outside src/.
fn build_inputs() -> Vec<String> {
    let mut inputs: Vec<String> = ["Cargo.toml", "Cargo.lock", "src"].map(String::from).into();
    if repo().join("build.rs").exists() {
        inputs.push("build.rs".into());
    }
    let mut stack = vec![repo().join("src")];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).expect("read src") {
            let path = entry.expect("entry").path();
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            let Ok(text) = std::fs::read_to_string(&path) else {
                continue;
            };
            for m in ["include_str!(\"", "include_bytes!(\""] {
                for (at, _) in text.match_indices(m) {
                    let rest = &text[at + m.len()..];
                    let rel = &rest[..rest.find('"').expect("closing quote")];
                    let full = dir.join(rel);
                    let mut norm = PathBuf::new();
                    for c in full.components() {
                        match c {
                            std::path::Component::ParentDir => {
                                norm.pop();
                            }
                            c => norm.push(c),
                        }
                    }
                    let inside = norm.strip_prefix(repo()).expect("inside the repository");
                    let top = inside.components().next().expect("a path");
                    let top = top.as_os_str().to_string_lossy().into_owned();
                    if !inputs.contains(&top) {
                        inputs.push(top);
                    }
                }
            }
        }
    }
    inputs
}

/// No docker build runs in CI, so a build input the image leaves out
/// (build.rs, an embedded folder) would be found at deploy time only: each
/// must be copied into the builder and let through the .dockerignore.
#[test]
fn the_image_gets_every_build_input() {
    let docker = read("docker/Dockerfile");
    let ignore = read(".dockerignore");
    let copied: Vec<&str> = docker
        .lines()
        .filter_map(|l| l.trim().strip_prefix("COPY "))
        .flat_map(|l| {
            let words: Vec<&str> = l
                .split_whitespace()
                .filter(|w| !w.starts_with("--"))
                .collect();
            // The last word is the destination.
            words[..words.len().saturating_sub(1)].to_vec()
        })
        .map(|w| w.trim_end_matches('/'))
        .collect();
    let inputs = build_inputs();
    assert!(inputs.iter().any(|i| i == "scenes"), "{inputs:?}");
    for input in &inputs {
        assert!(
            copied.contains(&input.as_str()),
            "docker/Dockerfile does not COPY `{input}` (copied: {copied:?})"
        );
        assert!(
            ignore.lines().any(|l| l.trim() == format!("!{input}")),
            ".dockerignore does not let `{input}` through"
        );
    }
}

#[test]
fn compose_roles_run_the_real_binary() {
    let (_, img) = dockerfile();
    let vars = example_env();
    let mut doc = yaml("docker/compose.yaml").remove(0);
    interpolate_tree(&mut doc, &vars);
    let services = at(&doc, &["services"]);
    let coord = at(services, &["coordinator"]);
    let worker = at(services, &["worker"]);
    assert!(
        !coord.is_null() && !worker.is_null(),
        "services coordinator and worker"
    );
    for (name, svc) in [("coordinator", coord), ("worker", worker)] {
        assert!(
            at(svc, &["container_name"]).is_null(),
            "{name}: container_name would break --scale"
        );
        assert_eq!(
            text(at(svc, &["build", "dockerfile"]), "build.dockerfile"),
            "docker/Dockerfile"
        );
        assert_eq!(text(at(svc, &["build", "context"]), "build.context"), "..");
        assert!(
            !at(svc, &["stop_grace_period"]).is_null(),
            "{name}: stop_grace_period"
        );
    }
    assert!(
        at(worker, &["ports"]).is_null(),
        "worker: published ports would collide when scaled"
    );
    let coord_role = compose_role("coordinator", coord, &img);
    let worker_role = compose_role("worker", worker, &img);

    // The published port maps to the port the coordinator listens on, and
    // its volume holds the data folder.
    let ports = strings(at(coord, &["ports"]), "coordinator ports");
    assert_eq!(ports.len(), 1, "the coordinator publishes one port");
    let container_port: u16 = ports[0]
        .rsplit(':')
        .next()
        .and_then(|p| p.parse().ok())
        .expect("port mapping HOST:CONTAINER");
    assert_eq!(
        listen_port(&coord_role.env["PORTALFARM_ADDR"]),
        container_port
    );
    let volumes = strings(at(coord, &["volumes"]), "coordinator volumes");
    let data = &coord_role.env["PORTALFARM_DATA"];
    let vol = volumes
        .iter()
        .find(|v| v.split(':').nth(1) == Some(data.as_str()))
        .unwrap_or_else(|| panic!("no volume mounted at PORTALFARM_DATA={data}: {volumes:?}"));
    let vol_name = vol.split(':').next().unwrap_or_default();
    assert!(
        at(&doc, &["volumes"]).get(vol_name).is_some(),
        "{vol_name} is a named volume"
    );
    assert!(
        img.volumes.contains(data),
        "the image declares VOLUME {data}"
    );

    // Workers find the coordinator by service name.
    let coordinator_url = worker_role.env["PORTALFARM_COORDINATOR"].clone();
    assert_eq!(
        port_of(&coordinator_url),
        ("coordinator".to_string(), container_port)
    );
    assert_eq!(
        worker_role.env["PORTALFARM_WORKER_TOKEN"],
        coord_role.env["PORTALFARM_WORKER_TOKEN"]
    );
    assert!(
        !worker_role.env.contains_key("PORTALFARM_TOKEN"),
        "workers need no client token"
    );
    let coord_probe = strings(at(coord, &["healthcheck", "test"]), "healthcheck.test");
    assert_eq!(coord_probe.first().map(String::as_str), Some("CMD"));
    let worker_probe = match at(worker, &["healthcheck", "test"]) {
        Value::Null => img.healthcheck.clone(),
        v => strings(v, "worker healthcheck")[1..].to_vec(),
    };

    let dir = tempfile::tempdir().expect("tempdir");
    let http = Http::new();
    let mut farm = start_farm(dir.path(), coord_role, worker_role, &coordinator_url, &http);
    farm.coord_role
        .assert_probe(&coord_probe[1..], &farm.coordinator, true);
    wait_registered(&mut farm, None);
    farm.worker_role
        .assert_probe(&worker_probe, &farm.worker, true);
    let token = farm.coord_role.env["PORTALFARM_TOKEN"].clone();
    http.render_a_job(
        &farm.base,
        &token,
        &mut [&mut farm.coordinator, &mut farm.worker],
    );
    let grace = duration(&text(
        at(worker, &["stop_grace_period"]),
        "stop_grace_period",
    ));
    assert_clean_exit(&mut farm.worker, grace);
    assert!(
        farm.worker.log().contains("worker stopped"),
        "{}",
        farm.worker.log()
    );
    assert_clean_exit(&mut farm.coordinator, grace);
}

// ---------------------------------------------------------- the image --

#[test]
fn image_default_command_serves() {
    let (raw, img) = dockerfile();
    assert_eq!(img.entrypoint, ["portalfarm"], "ENTRYPOINT");
    assert!(!img.cmd.is_empty(), "CMD names the default role");
    assert!(
        img.user
            .split(':')
            .next()
            .is_some_and(|u| u.parse::<u32>().is_ok_and(|u| u != 0)),
        "USER must be a numeric non-root uid (for runAsNonRoot): {:?}",
        img.user
    );
    assert!(img.expose.iter().any(|p| p == "8080"), "EXPOSE 8080");
    assert_eq!(
        img.healthcheck.first().map(String::as_str),
        Some(PROBE_IN_IMAGE)
    );
    assert!(
        raw.contains(&format!(
            "{PROBE_SOURCE} /out/usr/local/bin/{PROBE_IN_IMAGE}"
        )),
        "the image installs {PROBE_SOURCE} as {PROBE_IN_IMAGE}"
    );
    // `docker run -e PORTALFARM_TOKEN=... -e PORTALFARM_WORKER_TOKEN=... image`.
    let vars = example_env();
    let mut env = img.env.clone();
    for k in ["PORTALFARM_TOKEN", "PORTALFARM_WORKER_TOKEN"] {
        env.insert(k.into(), vars[k].clone());
    }
    let mut role = Role {
        what: "image default".into(),
        argv: img.entrypoint.iter().chain(&img.cmd).cloned().collect(),
        env,
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let addr = role.env["PORTALFARM_ADDR"].clone();
    assert!(addr.starts_with("0.0.0.0:"), "image listens on 0.0.0.0");
    let subst = [(
        role.env["PORTALFARM_DATA"].clone(),
        data.to_string_lossy().into_owned(),
    )];
    substitute(&mut role, &subst);
    let http = Http::new();
    let (mut serve, port) = spawn_on_any_port(&mut role, &addr, dir.path());
    let base = format!("http://127.0.0.1:{port}");
    http.wait_ok(&format!("{base}/healthz"), &mut serve);
    role.assert_probe(&img.healthcheck, &serve, true);
    let token = role.env["PORTALFARM_TOKEN"].clone();
    http.render_a_job(&base, &token, &mut [&mut serve]);
    assert_clean_exit(&mut serve, Duration::from_secs(10));
    assert!(data.exists(), "the database went to PORTALFARM_DATA");
}

/// A container running a one-off command of the image (a render, a
/// convergence study) has nothing to probe: the image's HEALTHCHECK calls
/// it healthy rather than failing a container that works, and calls a
/// process that is not portalfarm's unhealthy.
#[test]
fn one_off_commands_are_healthy_to_the_image_probe() {
    let (_, img) = dockerfile();
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = repo()
        .join("scenes/light.obj")
        .to_string_lossy()
        .into_owned();
    let out = dir.path().join("out").to_string_lossy().into_owned();
    // Each runs for far longer than the probe takes; killed on drop.
    let one_offs: [&[&str]; 2] = [
        &[
            "render",
            &scene,
            "-o",
            "x.exr",
            "--width",
            "64",
            "--height",
            "64",
            "--spp",
            "65536",
            "--threads",
            "1",
            "-q",
        ],
        &[
            "converge",
            &scene,
            "--methods",
            "none",
            "--width",
            "8",
            "--height",
            "8",
            "--budget",
            "600",
            "--ref-spp",
            "65536",
            "--out",
            &out,
        ],
    ];
    for args in one_offs {
        let role = Role {
            what: format!("one-off {}", args[0]),
            argv: std::iter::once("portalfarm")
                .chain(args.iter().copied())
                .map(String::from)
                .collect(),
            env: Env::new(),
        };
        let mut p = role.spawn(dir.path());
        std::thread::sleep(Duration::from_millis(100));
        p.assert_running();
        role.assert_probe(&img.healthcheck, &p, true);
    }
    let role = Role {
        what: "not portalfarm".into(),
        argv: vec!["portalfarm".into()],
        env: Env::new(),
    };
    let sleeper = std::process::Command::new("sleep")
        .arg("30")
        .spawn()
        .expect("spawn sleep");
    let other = Proc {
        child: sleeper,
        what: "sleep".into(),
        log: dir.path().join("none.log"),
        out: dir.path().join("none.out"),
    };
    let (ok, err) = role.probe(&img.healthcheck, &other);
    assert!(!ok && err.contains("not a portalfarm"), "{err}");
}

// --------------------------------------------------------- Kubernetes --

fn kind_of(v: &Value) -> String {
    text(at(v, &["kind"]), "kind")
}

fn name_of(v: &Value) -> String {
    text(at(v, &["metadata", "name"]), "metadata.name")
}

/// `$(VAR)` expansion as the kubelet does it for args and env values.
fn k8s_expand(s: &str, env: &Env) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find('$') {
        out.push_str(&rest[..i]);
        rest = &rest[i + 1..];
        if let Some(r) = rest.strip_prefix('$') {
            out.push('$');
            rest = r;
        } else if let Some(r) = rest.strip_prefix('(')
            && let Some(end) = r.find(')')
            && let Some(v) = env.get(&r[..end])
        {
            out.push_str(v);
            rest = &r[end + 1..];
        } else {
            out.push('$');
        }
    }
    out.push_str(rest);
    out
}

struct K8s {
    docs: Vec<Value>,
    secret: Value,
    image_name: String,
}

fn k8s() -> K8s {
    let kust = yaml("docker/k8s/kustomization.yaml").remove(0);
    assert_eq!(kind_of(&kust), "Kustomization");
    let resources = strings(at(&kust, &["resources"]), "resources");
    let mut docs = Vec::new();
    for r in &resources {
        assert!(!r.contains(".example."), "{r}: examples are not deployed");
        docs.extend(yaml(&format!("docker/k8s/{r}")));
    }
    // Every manifest in the folder is deployed, or an example.
    for e in std::fs::read_dir(repo().join("docker/k8s")).expect("docker/k8s") {
        let f = e.expect("entry").file_name().to_string_lossy().into_owned();
        if f.ends_with(".yaml") && f != "kustomization.yaml" && !f.contains(".example.") {
            assert!(resources.contains(&f), "{f} is not in kustomization.yaml");
        }
    }
    let secret = yaml("docker/k8s/secret.example.yaml").remove(0);
    assert_eq!(kind_of(&secret), "Secret");
    let images = seq(at(&kust, &["images"]), "images");
    let image_name = text(at(&images[0], &["name"]), "images[0].name");
    K8s {
        docs,
        secret,
        image_name,
    }
}

impl K8s {
    fn find(&self, kind: &str, pred: impl Fn(&Value) -> bool) -> &Value {
        self.docs
            .iter()
            .find(|d| kind_of(d) == kind && pred(d))
            .unwrap_or_else(|| panic!("no {kind} in the kustomization"))
    }

    /// The single container of a workload, as a role over the image.
    fn role(&self, workload: &Value, img: &Image, pod_name: &str) -> (Role, Value) {
        let what = format!("k8s {}", name_of(workload));
        let containers = seq(
            at(workload, &["spec", "template", "spec", "containers"]),
            &what,
        );
        assert_eq!(containers.len(), 1, "{what}: one container");
        let c = containers[0].clone();
        let image = text(at(&c, &["image"]), "image");
        assert_eq!(
            image.split(':').next(),
            Some(self.image_name.as_str()),
            "{what}: image {image} is not the one kustomization.yaml sets"
        );
        let mut env = img.env.clone();
        let mut own = Env::new();
        for e in seq(at(&c, &["env"]), &what) {
            let name = text(at(e, &["name"]), "env name");
            let value = if let Value::String(v) = at(e, &["value"]) {
                k8s_expand(v, &own)
            } else if let sk @ Value::Mapping(_) = at(e, &["valueFrom", "secretKeyRef"]) {
                assert_eq!(
                    text(at(sk, &["name"]), "secretKeyRef.name"),
                    name_of(&self.secret),
                    "{what}: {name} from another Secret than secret.example.yaml"
                );
                let key = text(at(sk, &["key"]), "secretKeyRef.key");
                let v = text(at(&self.secret, &["stringData", &key]), &key);
                // As a user's Secret after they set it: the example's
                // placeholders are refused by the coordinator.
                assert!(
                    v.to_ascii_lowercase().starts_with("replace-me"),
                    "secret.example.yaml's {key} is a placeholder, not a usable token: {v}"
                );
                format!("test-{key}-0123456789")
            } else if let Value::String(path) = at(e, &["valueFrom", "fieldRef", "fieldPath"]) {
                match path.as_str() {
                    "metadata.name" => pod_name.to_string(),
                    other => panic!("{what}: fieldRef {other} not modelled"),
                }
            } else {
                panic!("{what}: env {name}: form not modelled: {e:?}");
            };
            own.insert(name.clone(), value.clone());
            env.insert(name, value);
        }
        let entrypoint = match at(&c, &["command"]) {
            Value::Null => img.entrypoint.clone(),
            v => strings(v, &what),
        };
        let args = match at(&c, &["args"]) {
            Value::Null => img.cmd.clone(),
            v => strings(v, &what),
        };
        let argv = entrypoint
            .into_iter()
            .chain(args)
            .map(|a| k8s_expand(&a, &own))
            .collect();
        (Role { what, argv, env }, c)
    }
}

fn labels_match(selector: &Value, labels: &Value) -> bool {
    match selector {
        Value::Mapping(m) => m.iter().all(|(k, v)| labels.get(k) == Some(v)),
        _ => false,
    }
}

#[test]
fn kubernetes_roles_run_the_real_binary() {
    let (_, img) = dockerfile();
    let k = k8s();
    let sts = k.find("StatefulSet", |_| true);
    let deploy = k.find("Deployment", |_| true);
    let hpa = k.find("HorizontalPodAutoscaler", |_| true);
    let pod_labels = at(sts, &["spec", "template", "metadata", "labels"]);
    let svc = k.find("Service", |s| {
        labels_match(at(s, &["spec", "selector"]), pod_labels)
    });
    assert!(
        labels_match(at(sts, &["spec", "selector", "matchLabels"]), pod_labels),
        "StatefulSet selector"
    );
    assert!(
        labels_match(
            at(deploy, &["spec", "selector", "matchLabels"]),
            at(deploy, &["spec", "template", "metadata", "labels"])
        ),
        "Deployment selector"
    );
    assert!(
        !labels_match(
            at(svc, &["spec", "selector"]),
            at(deploy, &["spec", "template", "metadata", "labels"])
        ),
        "the coordinator Service must not select workers"
    );
    assert_eq!(
        text(at(sts, &["spec", "serviceName"]), "serviceName"),
        name_of(svc)
    );
    assert_eq!(
        text(at(sts, &["spec", "replicas"]), "replicas"),
        "1",
        "one coordinator"
    );

    // HPA on the workers' CPU; the Deployment leaves replicas to it.
    assert_eq!(
        text(at(hpa, &["apiVersion"]), "apiVersion"),
        "autoscaling/v2"
    );
    assert_eq!(
        text(at(hpa, &["spec", "scaleTargetRef", "kind"]), "kind"),
        "Deployment"
    );
    assert_eq!(
        text(at(hpa, &["spec", "scaleTargetRef", "name"]), "name"),
        name_of(deploy)
    );
    assert!(
        seq(at(hpa, &["spec", "metrics"]), "metrics")
            .iter()
            .any(|m| text(at(m, &["resource", "name"]), "metric") == "cpu"),
        "the HPA scales on CPU"
    );
    assert!(
        at(deploy, &["spec", "replicas"]).is_null(),
        "replicas belong to the HPA"
    );

    let pod = "portalfarm-worker-5d9c7b8f4-x2k7q";
    let (coord_role, coord_c) = k.role(sts, &img, "portalfarm-coordinator-0");
    let (worker_role, worker_c) = k.role(deploy, &img, pod);

    // Port names, the Service's target and the data volume line up.
    let addr = coord_role.env["PORTALFARM_ADDR"].clone();
    let cport = seq(at(&coord_c, &["ports"]), "ports")
        .iter()
        .find(|p| text(at(p, &["name"]), "port name") == "http")
        .map(|p| text(at(p, &["containerPort"]), "containerPort"))
        .expect("a container port named http");
    assert_eq!(listen_port(&addr).to_string(), cport);
    let sport = &seq(at(svc, &["spec", "ports"]), "service ports")[0];
    let target = text(at(sport, &["targetPort"]), "targetPort");
    assert!(
        target == "http" || target == cport,
        "Service targetPort {target}"
    );
    let data = coord_role.env["PORTALFARM_DATA"].clone();
    let mount = seq(at(&coord_c, &["volumeMounts"]), "volumeMounts")
        .iter()
        .find(|m| text(at(m, &["mountPath"]), "mountPath") == data)
        .map(|m| text(at(m, &["name"]), "mount name"))
        .unwrap_or_else(|| panic!("nothing mounted at PORTALFARM_DATA={data}"));
    assert!(
        seq(
            at(sts, &["spec", "volumeClaimTemplates"]),
            "volumeClaimTemplates"
        )
        .iter()
        .any(|t| name_of(t) == mount),
        "the data folder is on a volumeClaimTemplates PVC"
    );

    // Workers reach the coordinator through the Service.
    let coordinator_url = worker_role.env["PORTALFARM_COORDINATOR"].clone();
    let (host, port) = port_of(&coordinator_url);
    assert_eq!(host, name_of(svc), "workers use the Service's name");
    assert_eq!(port.to_string(), text(at(sport, &["port"]), "service port"));

    // Workers: resources for the HPA, probes, a grace period.
    for key in ["requests", "limits"] {
        assert!(
            !at(&worker_c, &["resources", key, "cpu"]).is_null(),
            "worker resources.{key}.cpu"
        );
    }
    let grace = text(
        at(
            deploy,
            &["spec", "template", "spec", "terminationGracePeriodSeconds"],
        ),
        "terminationGracePeriodSeconds",
    );
    let grace = Duration::from_secs(grace.parse().expect("seconds"));
    let exec =
        |probe: &str| -> Vec<String> { strings(at(&worker_c, &[probe, "exec", "command"]), probe) };
    let (ready, live) = (exec("readinessProbe"), exec("livenessProbe"));

    let dir = tempfile::tempdir().expect("tempdir");
    let http = Http::new();
    let mut farm = start_farm(dir.path(), coord_role, worker_role, &coordinator_url, &http);
    // The coordinator's HTTP probes.
    for probe in ["startupProbe", "livenessProbe", "readinessProbe"] {
        let get = at(&coord_c, &[probe, "httpGet"]);
        assert!(!get.is_null(), "coordinator {probe}.httpGet");
        let p = text(at(get, &["port"]), "probe port");
        assert!(p == "http" || p == cport, "{probe} port {p}");
        let path = text(at(get, &["path"]), "probe path");
        let r = http.get(&format!("{}{path}", farm.base), None);
        assert_eq!(r.map(|r| r.0), Some(200), "coordinator {probe} {path}");
    }
    wait_registered(&mut farm, Some(pod));
    farm.worker_role.assert_probe(&ready, &farm.worker, true);
    farm.worker_role.assert_probe(&live, &farm.worker, true);
    let token = farm.coord_role.env["PORTALFARM_TOKEN"].clone();
    http.render_a_job(
        &farm.base,
        &token,
        &mut [&mut farm.coordinator, &mut farm.worker],
    );
    // Coordinator gone: the worker is not ready, but alive (no restart).
    let sts_grace = text(
        at(
            sts,
            &["spec", "template", "spec", "terminationGracePeriodSeconds"],
        ),
        "terminationGracePeriodSeconds",
    );
    assert_clean_exit(
        &mut farm.coordinator,
        Duration::from_secs(sts_grace.parse().expect("seconds")),
    );
    farm.worker_role.assert_probe(&ready, &farm.worker, false);
    farm.worker_role.assert_probe(&live, &farm.worker, true);
    farm.worker.assert_running();
    assert_clean_exit(&mut farm.worker, grace);
}

#[test]
fn interpolation_matches_compose() {
    let vars: Env = [
        ("A".to_string(), "1".to_string()),
        ("E".into(), String::new()),
    ]
    .into_iter()
    .collect();
    assert_eq!(interpolate("x${A}y$A$$", &vars), "x1y1$");
    assert_eq!(interpolate("${B:-d}${E:-d}${E-d}", &vars), "dd");
    assert_eq!(interpolate("${A:?no}", &vars), "1");
    assert!(std::panic::catch_unwind(|| interpolate("${E:?no}", &Env::new())).is_err());
    assert_eq!(
        k8s_expand("--name=$(A) $(Z) $$(A)", &vars),
        "--name=1 $(Z) $(A)"
    );
}
