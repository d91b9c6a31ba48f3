//! Helpers shared by the farm tests: an in-process coordinator on
//! 127.0.0.1:0, a small scene, and a local reference render.
#![allow(dead_code)]

use std::net::SocketAddr;
use std::time::Duration;

use portalfarm::farm::coordinator::{self, CoordinatorConfig};
use portalfarm::farm::image::{ImageFormat, encode};
use portalfarm::render::{Film, RenderSettings, SettingsOverrides, render_frame};
use portalfarm::scene::Scene;
use tokio::sync::oneshot;

pub const SCENE: &str = include_str!("../farm_scene.obj");

pub struct Server {
    pub addr: SocketAddr,
    pub url: String,
    pub dir: tempfile::TempDir,
    stop: Option<oneshot::Sender<()>>,
    handle: Option<tokio::task::JoinHandle<()>>,
}

impl Server {
    pub async fn start(tweak: impl FnOnce(&mut CoordinatorConfig)) -> Server {
        let dir = tempfile::tempdir().expect("tempdir");
        Self::start_in(dir, tweak).await
    }

    pub async fn start_in(
        dir: tempfile::TempDir,
        tweak: impl FnOnce(&mut CoordinatorConfig),
    ) -> Server {
        let mut cfg = CoordinatorConfig::new(dir.path());
        cfg.poll_wait = Duration::from_millis(300);
        tweak(&mut cfg);
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = listener.local_addr().expect("addr");
        let (tx, rx) = oneshot::channel::<()>();
        let handle = tokio::spawn(async move {
            let r = coordinator::run(
                listener,
                async move {
                    let _ = rx.await;
                },
                cfg,
            )
            .await;
            if let Err(e) = r {
                panic!("coordinator failed: {e}");
            }
        });
        Server {
            addr,
            url: format!("http://{addr}"),
            dir,
            stop: Some(tx),
            handle: Some(handle),
        }
    }

    /// Graceful stop; hands back the data folder for a restart.
    pub async fn stop(mut self) -> tempfile::TempDir {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(h) = self.handle.take() {
            h.await.expect("coordinator task");
        }
        self.dir
    }
}

pub fn http() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(30))
        .build()
        .expect("client")
}

/// The resolved settings and local film of `SCENE` with `o`.
pub fn local_render(text: &str, o: &SettingsOverrides) -> (RenderSettings, Film) {
    let desc = portalfarm::scene::parse::parse_str(text, None).expect("scene parses");
    let settings = o
        .resolve(&desc.defaults, &portalfarm::render::Limits::default())
        .expect("settings");
    let scene = Scene::build(&desc).expect("scene builds");
    let (film, _) = render_frame(&scene, &settings, &|_| {});
    (settings, film)
}

pub fn pfm(film: &Film) -> Vec<u8> {
    encode(film, ImageFormat::Pfm).expect("pfm")
}

pub fn small() -> SettingsOverrides {
    SettingsOverrides {
        width: Some(24),
        height: Some(16),
        spp: Some(4),
        tile: Some(8),
        samples_per_pass: Some(2),
        ..Default::default()
    }
}

/// Starts `n` in-process workers (one thread each, named `{prefix}-{k}`)
/// against `url`; they stop when `stop` changes.
pub fn spawn_workers(
    url: &str,
    n: usize,
    prefix: &str,
    stop: &tokio::sync::watch::Receiver<bool>,
) -> Vec<tokio::task::JoinHandle<Result<(), portalfarm::farm::worker::WorkerError>>> {
    (0..n)
        .map(|k| {
            let cfg = portalfarm::farm::worker::WorkerConfig {
                coordinator: url.to_string(),
                token: None,
                threads: 1,
                name: format!("{prefix}-{k}"),
            };
            let mut rx = stop.clone();
            tokio::spawn(portalfarm::farm::worker::run(cfg, async move {
                let _ = rx.changed().await;
            }))
        })
        .collect()
}
