//! The run-folder scripts (`scripts/safetensors_io.py`, `mask-phase-start.py`,
//! `answers-phase-start.py`, `keep-phase-starts.py`) on small made-up run folders: what they
//! write, bit for bit where it matters, and that bad input is refused without writing anything.
//! They need python3, which CI has.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};

fn scripts() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts")
}

fn run_script(name: &str, args: &[&str]) -> Output {
    Command::new("python3")
        .arg(scripts().join(name))
        .args(args)
        .output()
        .expect("python3 runs")
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Writes `tensors` (name, shape, values) as candle does.
fn write(path: &Path, tensors: &[(&str, &[usize], Vec<f32>)]) {
    let map: HashMap<String, Tensor> = tensors
        .iter()
        .map(|(n, shape, v)| {
            (
                n.to_string(),
                Tensor::from_vec(v.clone(), *shape, &Device::Cpu).unwrap(),
            )
        })
        .collect();
    candle_core::safetensors::save(&map, path).unwrap();
}

/// Reads a file back with candle: name → (shape, the values' bits).
fn read(path: &Path) -> HashMap<String, (Vec<usize>, Vec<u32>)> {
    candle_core::safetensors::load(path, &Device::Cpu)
        .unwrap()
        .into_iter()
        .map(|(n, t)| {
            let shape = t.dims().to_vec();
            let bits = t
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect();
            (n, (shape, bits))
        })
        .collect()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn safetensors_io_rewrites_a_candle_file_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (
        dir.path().join("a.safetensors"),
        dir.path().join("b.safetensors"),
    );
    // Values whose bits tell a rounding or a lost sign apart.
    let odd = vec![-0.0, 1.0e-39, f32::MAX, -1.5, 0.1, 3.0];
    write(
        &a,
        &[("x.weight", &[2, 3], odd.clone()), ("y", &[1], vec![7.0])],
    );
    let code = format!(
        "import sys; sys.path.insert(0, {:?}); from safetensors_io import load, save\n\
         t, m = load({:?}); save({:?}, t, m)\n\
         print(sorted((k, v[0], v[1]) for k, v in t.items()))",
        s(&scripts()),
        s(&a),
        s(&b)
    );
    let out = Command::new("python3")
        .args(["-c", &code])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("('x.weight', 'F32', [2, 3])"),
        "{}",
        text(&out)
    );
    let back = read(&b);
    assert_eq!(back["x.weight"], (vec![2, 3], bits(&odd)));
    assert_eq!(back["y"], (vec![1], bits(&[7.0])));
}

/// A finished run with an answers phase: its state and its answers-start weights.
fn finished_run(dir: &Path, config: serde_json::Value) -> PathBuf {
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    let state = serde_json::json!({
        "config": config,
        "model": { "decoder": { "upscale_channels": [8, 4], "refine_kernel": 0 }, "tiers": [{}, {}, {}] },
        "losses": [["stage0", 1, 2.0], ["distill-high_accuracy", 1, 0.5], ["answers", 1, 0.9]],
        "phase": 8, "step": 40, "optimizer_t": 99,
    });
    std::fs::write(run.join("state.json"), state.to_string()).unwrap();
    write(
        &run.join("answers-start.safetensors"),
        &[
            ("mask_decoder.w", &[2], vec![1.0, 2.0]),
            ("reasoner.x", &[1], vec![3.0]),
        ],
    );
    run
}

/// A checkpoint with aux heads (and a non-aux tensor that must not win over the run's).
fn aux_checkpoint(dir: &Path, with_aux: bool) -> PathBuf {
    let path = dir.join(if with_aux {
        "aux.safetensors"
    } else {
        "noaux.safetensors"
    });
    let mut t: Vec<(&str, &[usize], Vec<f32>)> = vec![("reasoner.x", &[1], vec![-9.0])];
    if with_aux {
        t.push(("aux.cells", &[3], vec![0.5, 0.25, 0.125]));
    }
    write(&path, &t);
    path
}

fn state_of(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("state.json")).unwrap()).unwrap()
}

#[test]
fn mask_phase_start_builds_a_folder_at_the_mask_phase_with_a_zero_refining_convolution() {
    let dir = tempfile::tempdir().unwrap();
    let run = finished_run(
        dir.path(),
        serde_json::json!({ "seed": 1, "answer_steps": 6500 }),
    );
    let (aux, out) = (aux_checkpoint(dir.path(), true), dir.path().join("out"));
    let o = run_script(
        "mask-phase-start.py",
        &[
            s(&run),
            s(&aux),
            s(&out),
            "800",
            "0.0005",
            "3",
            "answer_cell_weight=20",
        ],
    );
    assert!(o.status.success(), "{}", text(&o));
    let t = read(&out.join("checkpoint.safetensors"));
    assert_eq!(
        t["reasoner.x"].1,
        bits(&[3.0]),
        "the run's weights, not the aux checkpoint's"
    );
    assert_eq!(t["aux.cells"].1, bits(&[0.5, 0.25, 0.125]));
    assert_eq!(
        t["mask_decoder.output_refine.weight"],
        (vec![4, 4, 3, 3], vec![0; 144])
    );
    assert_eq!(t["mask_decoder.output_refine.bias"], (vec![4], vec![0; 4]));
    let st = state_of(&out);
    assert_eq!(
        (
            st["phase"].as_u64(),
            st["step"].as_u64(),
            st["optimizer_t"].as_u64()
        ),
        (Some(1), Some(0), Some(0))
    );
    assert_eq!(st["losses"], serde_json::json!([["stage0", 1, 2.0]]));
    assert_eq!(st["config"]["mask_steps"], 800);
    assert_eq!(st["config"]["mask_lr"], 0.0005);
    assert_eq!(st["config"]["answer_cell_weight"], 20);
    assert_eq!(st["model"]["decoder"]["refine_kernel"], 3);

    // Refused, and nothing written: no aux heads; an existing folder.
    let none = dir.path().join("none");
    let o = run_script(
        "mask-phase-start.py",
        &[
            s(&run),
            s(&aux_checkpoint(dir.path(), false)),
            s(&none),
            "800",
            "0.0005",
            "0",
        ],
    );
    assert!(
        !o.status.success() && text(&o).contains("has no aux.* heads"),
        "{}",
        text(&o)
    );
    assert!(!none.exists());
    let o = run_script(
        "mask-phase-start.py",
        &[s(&run), s(&aux), s(&out), "800", "0.0005", "0"],
    );
    assert!(
        !o.status.success(),
        "an existing folder was overwritten: {}",
        text(&o)
    );
}

#[test]
fn answers_phase_start_builds_a_folder_at_the_answers_phase() {
    let dir = tempfile::tempdir().unwrap();
    let config = serde_json::json!({ "seed": 1, "answer_steps": 6500, "mask_steps": 800, "answer_cell_weight": 5.0 });
    let run = finished_run(dir.path(), config);
    let (aux, out) = (aux_checkpoint(dir.path(), true), dir.path().join("out"));
    let o = run_script(
        "answers-phase-start.py",
        &[s(&run), s(&aux), s(&out), "2000"],
    );
    assert!(o.status.success(), "{}", text(&o));
    let st = state_of(&out);
    // Stage 0, the mask phase, two phases for each of three tiers: the answers phase is 8.
    assert_eq!(
        (st["phase"].as_u64(), st["step"].as_u64()),
        (Some(8), Some(0))
    );
    assert_eq!(
        st["losses"],
        serde_json::json!([["stage0", 1, 2.0], ["distill-high_accuracy", 1, 0.5]])
    );
    assert_eq!(st["config"]["answer_steps"], 2000);
    assert!(
        st["config"].get("answer_cell_weight").is_none(),
        "the default weight is left out: {st}"
    );
    assert_eq!(
        std::fs::read(out.join("answers-start.safetensors")).unwrap(),
        std::fs::read(run.join("answers-start.safetensors")).unwrap()
    );
    assert_eq!(
        read(&out.join("checkpoint.safetensors"))["aux.cells"].1,
        bits(&[0.5, 0.25, 0.125])
    );
    let weighted = dir.path().join("weighted");
    let o = run_script(
        "answers-phase-start.py",
        &[s(&run), s(&aux), s(&weighted), "2000", "20"],
    );
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(state_of(&weighted)["config"]["answer_cell_weight"], 20.0);

    let plain = finished_run(&dir.path().join("plain"), serde_json::json!({ "seed": 1 }));
    let never = dir.path().join("never");
    let o = run_script(
        "answers-phase-start.py",
        &[s(&plain), s(&aux), s(&never), "2000"],
    );
    assert!(
        !o.status.success() && text(&o).contains("has no answers phase"),
        "{}",
        text(&o)
    );
    assert!(!never.exists());
}

fn wait_for(what: &str, timeout: Duration, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !done() {
        assert!(Instant::now() < deadline, "{what} within {timeout:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn keep_phase_starts_copies_each_phase_at_step_0_and_stops_with_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    let set_state = |phase: u64, step: u64| {
        let st = serde_json::json!({ "phase": phase, "step": step });
        std::fs::write(run.join("state.json"), st.to_string()).unwrap();
    };
    std::fs::write(run.join("checkpoint.safetensors"), b"phase 2 weights").unwrap();
    set_state(2, 0);
    let mut child = Command::new("python3")
        .arg(scripts().join("keep-phase-starts.py"))
        .args([s(&run), "--every", "0.05"])
        .spawn()
        .expect("python3 runs");
    let phases = dir.path().join("run-phases");
    wait_for("phase 2's copy", Duration::from_secs(20), || {
        phases.join("p2/state.json").exists()
    });
    assert_eq!(
        std::fs::read(phases.join("p2/checkpoint.safetensors")).unwrap(),
        b"phase 2 weights"
    );
    // Mid-phase: nothing is copied; the next phase's start is.
    std::fs::write(run.join("checkpoint.safetensors"), b"phase 2, later").unwrap();
    set_state(2, 30);
    std::thread::sleep(Duration::from_millis(300));
    std::fs::write(run.join("checkpoint.safetensors"), b"phase 3 weights").unwrap();
    set_state(3, 0);
    wait_for("phase 3's copy", Duration::from_secs(20), || {
        phases.join("p3/state.json").exists()
    });
    assert_eq!(
        std::fs::read(phases.join("p2/checkpoint.safetensors")).unwrap(),
        b"phase 2 weights",
        "a copy is never redone"
    );
    assert_eq!(
        std::fs::read(phases.join("p3/checkpoint.safetensors")).unwrap(),
        b"phase 3 weights"
    );
    std::fs::write(run.join("train-report.json"), "{}").unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("keep-phase-starts.py did not stop when the report appeared");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success());
    let log = std::fs::read_to_string(phases.join("log")).unwrap();
    assert_eq!(log.lines().count(), 2, "{log}");
    assert!(
        log.contains("phase 2 at step 0") && log.contains("phase 3 at step 0"),
        "{log}"
    );
}
