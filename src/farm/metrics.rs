//! The coordinator's counters and histograms, and their Prometheus text
//! exposition (format 0.0.4, written by hand: a few counters, gauges and
//! fixed-bucket histograms need no library).
//!
//! Counters live as long as the process (Prometheus treats a restart as a
//! counter reset). Gauges (jobs and workers by state) are computed from the
//! scheduler at scrape time by the `/metrics` handler.

use std::fmt::Write as _;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// A histogram over fixed upper bounds, in seconds.
#[derive(Debug)]
pub struct Histogram {
    bounds: &'static [f64],
    inner: Mutex<HistData>,
}

#[derive(Debug, Clone, Default)]
struct HistData {
    /// Per bucket (not cumulative); one more than `bounds` for +Inf.
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

/// Bounds for things that take milliseconds to seconds (lease waits,
/// database commits).
pub const FAST_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
];
/// Bounds for unit render times.
pub const SLOW_BUCKETS: &[f64] = &[
    0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0,
];

impl Histogram {
    pub fn new(bounds: &'static [f64]) -> Histogram {
        Histogram {
            bounds,
            inner: Mutex::new(HistData {
                counts: vec![0; bounds.len() + 1],
                sum: 0.0,
                count: 0,
            }),
        }
    }

    pub fn observe(&self, d: Duration) {
        let v = d.as_secs_f64();
        let i = self
            .bounds
            .iter()
            .position(|b| v <= *b)
            .unwrap_or(self.bounds.len());
        let mut h = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(c) = h.counts.get_mut(i) {
            *c += 1;
        }
        h.sum += v;
        h.count += 1;
    }

    /// Observations so far; only the tests read it.
    #[cfg(test)]
    pub fn count(&self) -> u64 {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).count
    }

    fn write(&self, out: &mut String, name: &str, help: &str) {
        let h = self.inner.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let _ = writeln!(out, "# HELP {name} {help}");
        let _ = writeln!(out, "# TYPE {name} histogram");
        let mut cum = 0u64;
        for (b, c) in self.bounds.iter().zip(&h.counts) {
            cum += c;
            let _ = writeln!(out, "{name}_bucket{{le=\"{b}\"}} {cum}");
        }
        let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {}", h.count);
        let _ = writeln!(out, "{name}_sum {}", h.sum);
        let _ = writeln!(out, "{name}_count {}", h.count);
    }
}

/// Everything the coordinator counts.
#[derive(Debug)]
pub struct Metrics {
    pub units_leased: AtomicU64,
    pub units_completed: AtomicU64,
    pub units_expired: AtomicU64,
    pub units_failed: AtomicU64,
    /// Pixel samples merged into jobs.
    pub samples: AtomicU64,
    /// Rays traced by the merged units (as the workers counted them).
    pub rays: AtomicU64,
    /// Accumulation films made (one per started job, 64 bytes a pixel).
    pub films_made: AtomicU64,
    /// Stored unit results folded into their job's partial film.
    pub units_folded: AtomicU64,
    /// Ended jobs forgotten after `--keep-finished-secs` (removed from the
    /// store too).
    pub jobs_forgotten: AtomicU64,
    /// From a lease request's arrival to its grant (includes waiting for
    /// work), once per unit granted; not the units a results reply grants
    /// (they never wait).
    pub lease_latency: Histogram,
    /// From a unit's lease to its accepted result.
    pub unit_seconds: Histogram,
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics {
            units_leased: AtomicU64::new(0),
            units_completed: AtomicU64::new(0),
            units_expired: AtomicU64::new(0),
            units_failed: AtomicU64::new(0),
            samples: AtomicU64::new(0),
            rays: AtomicU64::new(0),
            films_made: AtomicU64::new(0),
            units_folded: AtomicU64::new(0),
            jobs_forgotten: AtomicU64::new(0),
            lease_latency: Histogram::new(FAST_BUCKETS),
            unit_seconds: Histogram::new(SLOW_BUCKETS),
        }
    }
}

/// Adds `by` to counter `c`, saturating: a counter never goes down within a
/// process (Prometheus reads a decrease as a restart). `by` may be a peer's
/// number: a worker's result that said it traced 2^64 - 16 rays wrapped
/// `portalfarm_rays_total` round.
pub fn inc(c: &AtomicU64, by: u64) {
    let _ = c.fetch_update(Ordering::Relaxed, Ordering::Relaxed, |v| {
        Some(v.saturating_add(by))
    });
}

fn get(c: &AtomicU64) -> u64 {
    c.load(Ordering::Relaxed)
}

/// Gauges taken from the scheduler for one scrape.
#[derive(Debug, Clone, Default)]
pub struct Gauges {
    /// `(state, count)` for every job state, zeros included.
    pub jobs: Vec<(&'static str, u64)>,
    /// `(state, count)` for every worker state, zeros included.
    pub workers: Vec<(&'static str, u64)>,
    pub live_leases: u64,
    /// Long polls waiting for work now.
    pub parked_polls: u64,
    /// The store's last commit was refused for a full disk.
    pub disk_full: bool,
}

impl Metrics {
    /// The Prometheus text exposition.
    pub fn render(&self, g: &Gauges, db_ok: bool, db_write: &Histogram) -> String {
        let mut out = String::new();
        // Which renderer this farm's samples come from (render::version):
        // after an upgrade, a dashboard shows every coordinator's at once.
        let _ = writeln!(
            out,
            "# HELP portalfarm_build_info The coordinator's version and renderer id; workers must share the renderer.\n\
             # TYPE portalfarm_build_info gauge\n\
             portalfarm_build_info{{version=\"{}\",renderer=\"{}\"}} 1",
            env!("CARGO_PKG_VERSION"),
            crate::render::version::renderer_id()
        );
        let gauge_family = |out: &mut String, name: &str, help: &str, rows: &[(&str, u64)]| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} gauge");
            for (state, n) in rows {
                let _ = writeln!(out, "{name}{{state=\"{state}\"}} {n}");
            }
        };
        gauge_family(
            &mut out,
            "portalfarm_jobs",
            "Jobs known to the coordinator, by state.",
            &g.jobs,
        );
        gauge_family(
            &mut out,
            "portalfarm_workers",
            "Workers seen in the last hour, by state (idle, rendering, stopping, offline).",
            &g.workers,
        );
        let gauge = |out: &mut String, name: &str, help: &str, v: u64| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} gauge");
            let _ = writeln!(out, "{name} {v}");
        };
        gauge(
            &mut out,
            "portalfarm_leases_live",
            "Leases currently held by workers.",
            g.live_leases,
        );
        gauge(
            &mut out,
            "portalfarm_parked_polls",
            "Workers' long polls waiting for work now.",
            g.parked_polls,
        );
        gauge(
            &mut out,
            "portalfarm_database_up",
            "1 if the database answered this scrape, else 0.",
            u64::from(db_ok),
        );
        gauge(
            &mut out,
            "portalfarm_disk_full",
            "1 while the database's last write was refused for a full disk (every write is a 503 until one commits), else 0.",
            u64::from(g.disk_full),
        );
        let counter = |out: &mut String, name: &str, help: &str, v: u64| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} counter");
            let _ = writeln!(out, "{name} {v}");
        };
        let _ = writeln!(
            out,
            "# HELP portalfarm_units_total Work units by what happened to them: leased, completed (result merged), expired (lease ran out), failed (reported failure or rejected result)."
        );
        let _ = writeln!(out, "# TYPE portalfarm_units_total counter");
        for (event, c) in [
            ("leased", &self.units_leased),
            ("completed", &self.units_completed),
            ("expired", &self.units_expired),
            ("failed", &self.units_failed),
        ] {
            let _ = writeln!(
                out,
                "portalfarm_units_total{{event=\"{event}\"}} {}",
                get(c)
            );
        }
        counter(
            &mut out,
            "portalfarm_samples_total",
            "Pixel samples merged into jobs.",
            get(&self.samples),
        );
        counter(
            &mut out,
            "portalfarm_rays_total",
            "Rays traced (camera, bounce and shadow) by merged units.",
            get(&self.rays),
        );
        counter(
            &mut out,
            "portalfarm_films_made_total",
            "Accumulation films made for started jobs (64 bytes a pixel; one per job).",
            get(&self.films_made),
        );
        counter(
            &mut out,
            "portalfarm_units_folded_total",
            "Stored unit results folded into their running job's partial film (and deleted).",
            get(&self.units_folded),
        );
        counter(
            &mut out,
            "portalfarm_jobs_forgotten_total",
            "Ended jobs forgotten, with their films, after --keep-finished-secs.",
            get(&self.jobs_forgotten),
        );
        self.lease_latency.write(
            &mut out,
            "portalfarm_lease_latency_seconds",
            "Time from a worker's lease request to the grant of a unit, waiting for work included (not units granted with results).",
        );
        self.unit_seconds.write(
            &mut out,
            "portalfarm_unit_render_seconds",
            "Time from a unit's lease to its accepted result (scene fetch, render and upload).",
        );
        db_write.write(
            &mut out,
            "portalfarm_db_write_seconds",
            "Time a durable database commit took, as its caller waited for it.",
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative() {
        let m = Metrics::default();
        let db = Histogram::new(FAST_BUCKETS);
        db.observe(Duration::from_micros(100));
        db.observe(Duration::from_millis(3));
        db.observe(Duration::from_secs(100));
        inc(&m.units_leased, 2);
        let text = m.render(&Gauges::default(), true, &db);
        assert!(text.contains("portalfarm_db_write_seconds_bucket{le=\"0.0005\"} 1\n"));
        assert!(text.contains("portalfarm_db_write_seconds_bucket{le=\"0.005\"} 2\n"));
        assert!(text.contains("portalfarm_db_write_seconds_bucket{le=\"30\"} 2\n"));
        assert!(text.contains("portalfarm_db_write_seconds_bucket{le=\"+Inf\"} 3\n"));
        assert!(text.contains("portalfarm_db_write_seconds_count 3\n"));
        assert!(text.contains("portalfarm_units_total{event=\"leased\"} 2\n"));
    }

    /// A counter fed huge numbers stops at the largest, never wrapping
    /// round below what it read before.
    #[test]
    fn counters_saturate() {
        let m = Metrics::default();
        inc(&m.rays, u64::MAX - 15);
        inc(&m.rays, 10);
        assert_eq!(get(&m.rays), u64::MAX - 5);
        inc(&m.rays, u64::MAX - 15);
        assert_eq!(get(&m.rays), u64::MAX);
    }
}
