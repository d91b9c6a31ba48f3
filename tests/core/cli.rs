//! The `portalfarm` command line, run as a user would run it.

use std::path::Path;
use std::process::Command;

fn portalfarm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_portalfarm"))
}

fn render(scene: &str, out: &Path, extra: &[&str]) {
    let o = portalfarm()
        .args([
            "render", scene, "-q", "--width", "40", "--height", "30", "--spp", "3", "-o",
        ])
        .arg(out)
        .args(extra)
        .output()
        .expect("run portalfarm");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary = String::from_utf8_lossy(&o.stdout);
    assert!(
        summary.contains("40x30, 3 spp") && summary.contains("rays/s"),
        "{summary}"
    );
}

/// `--tile` and `--threads` never change a byte (DESIGN.md section 3).
#[test]
fn tiles_and_threads_do_not_change_the_image() {
    let dir = tempfile::tempdir().expect("tempdir");
    for scene in ["scenes/hallway.obj", "scenes/light.obj"] {
        let a = dir.path().join("a.pfm");
        render(scene, &a, &["--tile", "8", "--threads", "1"]);
        let a = std::fs::read(a).expect("a");
        assert_eq!(a.len(), 3 * 4 * 40 * 30 + "PF\n40 30\n-1.0\n".len());
        // 20 tiles of 8 shared by 2 and 4 threads (merged in whatever order
        // they finish), and one tile of 64.
        for split in [["8", "2"], ["8", "4"], ["64", "2"]] {
            let b = dir.path().join("b.pfm");
            render(scene, &b, &["--tile", split[0], "--threads", split[1]]);
            let b = std::fs::read(b).expect("b");
            assert!(
                a == b,
                "{scene}: images differ with tile {} and {} threads",
                split[0],
                split[1]
            );
        }
    }
}

/// `--threads 100000` once spent its time creating threads.
#[test]
fn too_many_threads_are_refused() {
    for command in ["render", "converge"] {
        let o = portalfarm()
            .args([command, "scenes/basic.obj", "--threads", "100000"])
            .output()
            .expect("run portalfarm");
        assert!(!o.status.success(), "{command}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("--threads") && err.contains("0..=256"),
            "{command}: {err}"
        );
    }
}

/// `converge` refuses, by name and before it renders or makes its folder,
/// what would measure nothing or the wrong thing: an odd or too large
/// `--ref-spp` (5 became 4 unsaid, 200000 blamed `spp`), a method named
/// twice (two ladders in one curve), the biased `whitted` as the
/// reference, `--max-spp 0`, a BSDF-only reference of a point light.
#[test]
fn converge_refuses_settings_that_would_mismeasure() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let out = tmp.path().join("out");
    let out_s = out.to_string_lossy().into_owned();
    for (args, needle) in [
        (&["--ref-spp", "5"][..], "--ref-spp 5"),
        (&["--ref-spp", "200000"], "--ref-spp 200000"),
        (&["--methods", "mis,none,mis"], "`mis` is named twice"),
        (&["--ref-integrator", "whitted"], "whitted is biased"),
        (&["--max-spp", "0"], "--max-spp"),
    ] {
        let o = portalfarm()
            .args(["converge", "scenes/basic.obj", "--out", &out_s])
            .args(args)
            .output()
            .expect("run portalfarm");
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!out.exists(), "{args:?}: made the folder");
    }
    // BSDF sampling never finds a point light: no reference of it.
    let o = portalfarm()
        .args(["converge", "scenes/point-light.obj", "--out", &out_s])
        .args(["--ref-integrator", "reference"])
        .output()
        .expect("run portalfarm");
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("has point lights"), "{err}");
    assert!(!out.exists(), "made the folder");
}

/// A cached reference is the scene's as parsed: editing a material library
/// the scene names makes a new one (the key hashed the scene file alone,
/// so the old reference was reused).
#[test]
fn converge_references_follow_the_material_libraries() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path();
    std::fs::write(dir.join("m.mtl"), "newmtl grey\nKd 0.8 0.8 0.8\n").expect("mtl");
    std::fs::write(
        dir.join("s.obj"),
        "camera 0 1 5  0 1 0  0 1 0  45\nbackground 1 1 1\nmtllib m.mtl\nplane 0 0 0  0 1 0  grey\n",
    )
    .expect("scene");
    let run_with = |extra: &[&str]| {
        let o = portalfarm()
            .current_dir(dir)
            .args([
                "converge",
                "s.obj",
                "--width",
                "8",
                "--height",
                "8",
                "--ref-spp",
                "4",
                "--budget",
                "0.01",
                "--max-spp",
                "1",
                "--methods",
                "none",
                "--out",
                "out",
            ])
            .args(extra)
            .output()
            .expect("run portalfarm");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let mut refs: Vec<String> = std::fs::read_dir(dir.join("out"))
            .expect("out")
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with("reference-") && n.ends_with(".a.pfm"))
            .collect();
        refs.sort();
        refs
    };
    let run = || run_with(&[]);
    let first = run();
    assert_eq!(first.len(), 1, "{first:?}");
    // The plot: a 900x640 PNG with a chart drawn on its white.
    let plot = image::open(dir.join("out/convergence.png"))
        .expect("convergence.png decodes")
        .to_rgb8();
    assert_eq!(plot.dimensions(), (900, 640));
    let white = plot.pixels().filter(|p| p.0 == [255, 255, 255]).count();
    let drawn = plot.pixels().len() - white;
    assert!(
        drawn > 1000 && white > 900 * 640 / 2,
        "{drawn} drawn, {white} white"
    );
    assert_eq!(run(), first, "the same scene reuses its reference");
    std::fs::write(dir.join("m.mtl"), "newmtl grey\nKd 0.2 0.2 0.2\n").expect("mtl");
    let second = run();
    assert_eq!(
        second.len(),
        2,
        "an edited .mtl reused the reference: {second:?}"
    );
    // A BSDF-only reference draws no points on portals: one for any count.
    let bsdf = ["--ref-integrator", "reference", "--portal-samples"];
    let third = run_with(&[&bsdf[..], &["2"]].concat());
    assert_eq!(third.len(), 3, "{third:?}");
    assert_eq!(run_with(&[&bsdf[..], &["3"]].concat()), third);
}

/// Image sides past what a scene's `resolution` may be are refused by the
/// option, on every command that takes one (a wide sliver passed the pixel
/// limit and rendered, or for `submit` was sent to the coordinator).
#[test]
fn image_sides_past_the_limit_are_refused() {
    for command in ["render", "converge", "submit"] {
        for option in ["--width", "--height"] {
            let o = portalfarm()
                .args([command, "scenes/basic.obj", option, "16385"])
                .output()
                .expect("run portalfarm");
            assert_eq!(o.status.code(), Some(2), "{command} {option}");
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(
                err.contains(option) && err.contains("1..=16384"),
                "{command} {option}: {err}"
            );
        }
    }
}

/// The farm's numeric options outside what works are refused by name: a
/// lease of u64::MAX ms was taken and answered heartbeat intervals of
/// 6e18 ms, and zero failures allowed failed every job at once.
#[test]
fn farm_options_out_of_range_are_refused() {
    let cases: [&[&str]; 11] = [
        &["coordinator", "--lease-ms", "18446744073709551615"],
        // Units are numbered in 32 bits: past that a job never completed.
        &["coordinator", "--max-units", "4294967296"],
        &["coordinator", "--lease-ms", "0"],
        &["coordinator", "--max-unit-failures", "0"],
        &["coordinator", "--max-spp", "0"],
        &["coordinator", "--max-pixels", "0"],
        &["coordinator", "--header-timeout-ms", "0"],
        // These were raised to a floor without a word.
        &["coordinator", "--poll-wait-ms", "0"],
        &["coordinator", "--events-max-secs", "0"],
        &["coordinator", "--body-timeout-ms", "5"],
        &[
            "worker",
            "--coordinator",
            "http://127.0.0.1:9",
            "--threads",
            "100000",
        ],
    ];
    let data = tempfile::tempdir().expect("tempdir");
    for args in cases {
        // Taken, the option would start a server that runs until killed.
        let mut cmd = portalfarm();
        cmd.args(args);
        if args[0] != "worker" {
            cmd.args(["--addr", "127.0.0.1:0", "--data"])
                .arg(data.path());
        }
        let mut child = cmd
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("run portalfarm");
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        while child.try_wait().expect("wait").is_none() && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let _ = child.kill();
        let o = child.wait_with_output().expect("output");
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        let flag = args[args.len() - 2];
        assert!(err.contains(flag), "{args:?}: {err}");
    }
}

/// `render -o` and `submit -o` into a folder that does not exist, onto a
/// folder, or where nothing may be written fail before the render (render
/// failed writing the image, the render lost) or before anything is sent
/// (here to a port nobody listens on).
#[test]
fn render_and_submit_check_the_image_folder_first() {
    let out = ["-o", "/nonexistent-portalfarm-dir/a.png"];
    let render = [
        "render",
        "scenes/basic.obj",
        "--width",
        "8",
        "--height",
        "8",
        "--spp",
        "1",
    ];
    let submit = [
        "submit",
        "scenes/basic.obj",
        "--server",
        "http://127.0.0.1:9",
    ];
    let tmp = tempfile::tempdir().expect("tempdir");
    let folder = tmp.path().join("dir.png");
    std::fs::create_dir(&folder).expect("folder");
    let folder = folder.to_string_lossy().into_owned();
    // A path ending in a slash names a folder whether anything is there or
    // a file is: both were found out only by the write after the render.
    let file = tmp.path().join("file.png");
    std::fs::write(&file, b"x").expect("file");
    let (slashed_file, slashed_new) = (
        format!("{}/", file.display()),
        format!("{}/", tmp.path().join("new.png").display()),
    );
    for (path, needle) in [
        (
            slashed_file.as_str(),
            format!("{slashed_file}: names a folder"),
        ),
        (
            slashed_new.as_str(),
            format!("{slashed_new}: names a folder"),
        ),
        (
            out[1],
            "/nonexistent-portalfarm-dir: no such folder".to_string(),
        ),
        // A folder in the way, and a place nothing may be written to
        // (/proc refuses even root): the render was done, then lost.
        (&folder, format!("{folder}: is a folder")),
        (
            "/proc/portalfarm.png",
            "/proc/portalfarm.png: cannot be written".to_string(),
        ),
    ] {
        for args in [&render[..], &submit[..]] {
            let o = portalfarm()
                .args(args)
                .args(["-o", path])
                .output()
                .expect("run portalfarm");
            assert!(!o.status.success(), "{args:?}");
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(err.contains(&needle), "{args:?} -o {path}: {err}");
        }
    }
    // Nothing is left beside a path that can be written.
    let png = tmp.path().join("a.png");
    let o = portalfarm()
        .args(render)
        .args(["-o", &png.to_string_lossy()])
        .output()
        .expect("run portalfarm");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut left: Vec<_> = std::fs::read_dir(tmp.path())
        .expect("dir")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name())
        .collect();
    left.sort();
    assert_eq!(
        left,
        ["a.png", "dir.png", "file.png"].map(std::ffi::OsString::from)
    );
}

/// No command writes over its scene file: `render scene.png` took the
/// scene's name with `.png` as its output, the scene itself, and
/// `convert a.obj -o a.obj` rewrote it without its comments.
#[test]
fn the_scene_file_is_never_the_output() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let scene = std::fs::read("scenes/basic.obj").expect("scene");
    let as_png = tmp.path().join("scene.png");
    let as_obj = tmp.path().join("scene.obj");
    std::fs::write(&as_png, &scene).expect("write");
    std::fs::write(&as_obj, &scene).expect("write");
    let small = ["--width", "8", "--height", "8", "--spp", "1"];
    let png = as_png.to_string_lossy().into_owned();
    let obj = as_obj.to_string_lossy().into_owned();
    // The same file under another spelling is still the same file.
    let again = |name: &str| {
        tmp.path()
            .join(".")
            .join(name)
            .to_string_lossy()
            .into_owned()
    };
    let (png_again, obj_again) = (again("scene.png"), again("scene.obj"));
    // And a hard link to it (an image written in place writes through).
    let linked = tmp.path().join("linked.png");
    std::fs::hard_link(&as_png, &linked).expect("hard link");
    let linked = linked.to_string_lossy().into_owned();
    let runs: [Vec<&str>; 5] = [
        [vec!["render", &png], small.to_vec()].concat(),
        [vec!["render", &png, "-o", &png_again], small.to_vec()].concat(),
        [vec!["render", &png, "-o", &linked], small.to_vec()].concat(),
        vec!["convert", &obj, "-o", &obj_again],
        vec![
            "submit",
            &png,
            "--server",
            "http://127.0.0.1:9",
            "-o",
            &png_again,
        ],
    ];
    for args in runs {
        let o = portalfarm().args(&args).output().expect("run portalfarm");
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("is the scene file itself"), "{args:?}: {err}");
    }
    assert_eq!(std::fs::read(&as_png).expect("read"), scene);
    assert_eq!(std::fs::read(&as_obj).expect("read"), scene);
}

/// Nobody reading the output (`| head`) is no failure: `println!` panicked
/// (exit 101, "failed printing to stdout: Broken pipe") once the image was
/// written. Standard output and standard error are closed before the
/// render ends, so its summary line (stdout) and its warning of clipped
/// samples (stderr) find them closed; so does an error's message.
#[test]
fn a_closed_output_is_no_failure() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let out = tmp.path().join("a.png");
    let lamp = tmp.path().join("lamp.obj");
    std::fs::write(
        &lamp,
        "camera 0 1 0  0 0 0  0 0 -1  60\nmaterial w diffuse 0.8 0.8 0.8\n\
         plane 0 0 0  0 1 0  w\npointlight 0 0.15 0  1e9 1e9 1e9\n\
         sphere 0 0 -3  1 w\n",
    )
    .expect("scene");
    for closed in ["stdout", "stderr", "both"] {
        let mut cmd = portalfarm();
        cmd.arg("render")
            .arg(&lamp)
            .args(["--width", "160", "--height", "120", "--spp", "16"])
            .arg("-o")
            .arg(&out)
            .stdin(std::process::Stdio::null());
        let piped = || std::process::Stdio::piped();
        match closed {
            "stdout" => cmd.stdout(piped()).stderr(std::process::Stdio::null()),
            "stderr" => cmd.stdout(std::process::Stdio::null()).stderr(piped()),
            _ => cmd.stdout(piped()).stderr(piped()),
        };
        let mut child = cmd.spawn().expect("run portalfarm");
        // The read ends dropped: every write after this is a broken pipe.
        drop(child.stdout.take());
        drop(child.stderr.take());
        let status = child.wait().expect("wait");
        assert!(status.success(), "{closed} closed: {status}");
        assert!(out.exists(), "{closed} closed: no image");
        std::fs::remove_file(&out).expect("remove");
    }
    // An error told to nobody still fails as an error (1), not a panic (101).
    let mut child = portalfarm()
        .args(["render", "no-such-scene.obj"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run portalfarm");
    drop(child.stderr.take());
    assert_eq!(child.wait().expect("wait").code(), Some(1));
}

#[test]
fn every_output_format_is_written() {
    let dir = tempfile::tempdir().expect("tempdir");
    for ext in ["png", "pfm", "exr"] {
        let out = dir.path().join(format!("x.{ext}"));
        render("scenes/basic.obj", &out, &[]);
        let bytes = std::fs::read(&out).expect("output");
        let magic: &[u8] = match ext {
            "png" => b"\x89PNG",
            "pfm" => b"PF\n",
            _ => b"\x76\x2f\x31\x01",
        };
        assert!(bytes.starts_with(magic), "{ext}");
    }
}

#[test]
fn bad_scene_fails_with_file_and_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = dir.path().join("bad.obj");
    std::fs::write(
        &scene,
        "camera 0 0 5 0 0 0 0 1 0 40\nmaterial m diffuse 1 1 1\nsphere 0 0 0 -1 m\n",
    )
    .expect("write");
    let o = portalfarm()
        .arg("render")
        .arg(&scene)
        .arg("-q")
        .output()
        .expect("run");
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("bad.obj:3"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn convert_round_trips_through_json() {
    let dir = tempfile::tempdir().expect("tempdir");
    let json = dir.path().join("s.json");
    let obj = dir.path().join("s.obj");
    for scene in ["scenes/light-blocked.obj", "scenes/aerial.obj"] {
        for (i, o) in [(scene.as_ref(), &json), (json.as_path(), &obj)] {
            let st = portalfarm()
                .arg("convert")
                .arg(i)
                .arg("-o")
                .arg(o)
                .status()
                .expect("run");
            assert!(st.success());
        }
        let a = portalfarm::scene::parse::load_file(Path::new(scene)).expect("original");
        let b = portalfarm::scene::parse::load_file(&json).expect("json");
        let c = portalfarm::scene::parse::load_file(&obj).expect("obj again");
        assert_eq!(a, b);
        assert_eq!(a, c);
    }
}

#[test]
fn debug_pixel_prints_one_sample() {
    let o = portalfarm()
        .args([
            "render",
            "scenes/basic.obj",
            "--width",
            "40",
            "--height",
            "30",
            "--debug-pixel",
            "20,15,0",
        ])
        .output()
        .expect("run");
    assert!(o.status.success());
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.starts_with("pixel (20, 15) sample 0: radiance"),
        "{out}"
    );
    // The exact bits of the three channels, equal to the rounded values.
    let (rounded, bits) = out.split_once("\nbits ").expect("a bits line");
    let rounded: Vec<f64> = rounded
        .split("radiance ")
        .nth(1)
        .and_then(|r| r.split(',').next())
        .expect("radiance values")
        .split_whitespace()
        .map(|v| v.parse().expect("a number"))
        .collect();
    let (bits, renderer) = bits.split_once(", renderer ").expect("renderer");
    let exact: Vec<f64> = bits
        .split_whitespace()
        .map(|b| f64::from_bits(u64::from_str_radix(b, 16).expect("hex bits")))
        .collect();
    assert_eq!(exact.len(), 3, "{out}");
    for (e, r) in exact.iter().zip(&rounded) {
        assert!((e - r).abs() <= 5e-10 * e.abs().max(1.0), "{out}");
    }
    let version = portalfarm().arg("--version").output().expect("run");
    assert_eq!(
        String::from_utf8_lossy(&version.stdout).trim(),
        format!("portalfarm {}", renderer.trim())
    );
}

/// `render` says how many samples were clipped at the film's fixed-point
/// bound (a floor just under a point light of 1e9 W/sr), and says nothing
/// of clipping when none were (1e7 W/sr).
#[test]
fn render_warns_of_clipped_samples() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = |i: &str| {
        let scene = dir.path().join("lamp.obj");
        std::fs::write(
            &scene,
            format!(
                "camera 0 1 0  0 0 0  0 0 -1  60\nmaterial w diffuse 0.8 0.8 0.8\n\
                 plane 0 0 0  0 1 0  w\npointlight 0 0.15 0  {i} {i} {i}\n"
            ),
        )
        .expect("scene");
        let o = portalfarm()
            .arg("render")
            .arg(&scene)
            .args(["-q", "--width", "8", "--height", "6", "--spp", "2", "-o"])
            .arg(dir.path().join("lamp.pfm"))
            .output()
            .expect("run portalfarm");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let bright = run("1e9");
    let n: u64 = bright
        .split("warning: ")
        .nth(1)
        .and_then(|w| w.strip_suffix('\n').unwrap_or(w).split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count of clipped samples: {bright}"));
    assert!(
        n > 0 && n < 8 * 6 * 2 && bright.contains("samples clipped at radiance 2^31"),
        "{bright}"
    );
    let dim = run("1e7");
    assert!(!dim.contains("clipped"), "{dim}");
}

/// `converge` warns of clipped samples in its renders and its reference
/// too, as `render` does: their error against the reference would say
/// nothing of them.
#[test]
fn converge_warns_of_clipped_samples() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        dir.path().join("lamp.obj"),
        "camera 0 1 0  0 0 0  0 0 -1  60\nmaterial w diffuse 0.8 0.8 0.8\n\
         plane 0 0 0  0 1 0  w\npointlight 0 0.15 0  1e9 1e9 1e9\n",
    )
    .expect("scene");
    let o = portalfarm()
        .current_dir(dir.path())
        .args(["converge", "lamp.obj", "--width", "8", "--height", "6"])
        .args(["--ref-spp", "4", "--budget", "0.01", "--max-spp", "1"])
        .args(["--methods", "none", "--out", "out"])
        .output()
        .expect("run portalfarm");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    for what in ["reference", "none at 1 spp"] {
        assert!(
            err.lines()
                .any(|l| l.starts_with(&format!("warning: {what}: "))
                    && l.ends_with("samples clipped at radiance 2^31 in some channel")),
            "no clipped warning for {what}: {err}"
        );
    }
}

/// `--debug-pixel` writes no image, so `-o` with it is refused, naming
/// both, before anything is traced (it was ignored: the user waited for a
/// file that never came).
#[test]
fn debug_pixel_with_an_output_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("x.png");
    let o = portalfarm()
        .args(["render", "scenes/basic.obj", "--debug-pixel", "1,1,0", "-o"])
        .arg(&out)
        .output()
        .expect("run");
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--debug-pixel") && err.contains("--output"),
        "{err}"
    );
    assert!(
        o.stdout.is_empty(),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    assert!(!out.exists());
}

/// A frame that does not fit in the memory that is free is refused before
/// it renders, with what it needs and what is free: under `ulimit -v` of
/// 1 GB, 8192x8192 (a 4.3 GB film) fails at once, and nothing is
/// allocated. With `--no-memory-check` it is not refused, and dies at the
/// film's allocation instead, as every such render did.
#[test]
fn a_render_that_does_not_fit_in_memory_is_refused_first() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("big.exr");
    let run = |extra: &str| {
        Command::new("sh")
            .arg("-c")
            .arg(format!(
                "ulimit -v 1000000 && exec \"$0\" render scenes/basic.obj -q \
                 --width 8192 --height 8192 --spp 1 --threads 1 -o \"$1\" {extra}"
            ))
            .arg(env!("CARGO_BIN_EXE_portalfarm"))
            .arg(&out)
            .output()
            .expect("run portalfarm under sh")
    };
    let o = run("");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("rendering 8192x8192 to exr needs about 6.4 GB")
            && err.contains("--no-memory-check"),
        "{err}"
    );
    assert!(!out.exists());
    let o = run("--no-memory-check");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(!err.contains("--no-memory-check"), "{err}");

    // Tiles count too: 8192x4096 to PNG is 2.8 GB of film and encoding,
    // which 3.5 GB of address space holds, but two threads' 4096x4096
    // tiles beside the film need 4.3 GB (the render passed the check and
    // aborted at the second tile's allocation).
    let png = dir.path().join("big.png");
    let o = Command::new("sh")
        .arg("-c")
        .arg(
            "ulimit -v 3500000 && exec \"$0\" render scenes/basic.obj -q \
             --width 8192 --height 4096 --spp 1 --tile 4096 --threads 2 -o \"$1\"",
        )
        .arg(env!("CARGO_BIN_EXE_portalfarm"))
        .arg(&png)
        .output()
        .expect("run portalfarm under sh");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("rendering 8192x4096 to png needs about 4.3 GB"),
        "{err}"
    );
    assert!(!png.exists());
}
