//! Property tests of every reader (issue 15): valid files mutated at the byte level (bytes
//! flipped, ranges deleted, duplicated or cut, random bytes inserted) and structured nonsense
//! must give `Ok` or a one-line error that names the file, never a panic; and the regression
//! corpus (`tests/corpus/<reader>/`: inputs that once crashed, hung or fooled qube) replays
//! with the outcome its file name promises (`refuse_*`: an error, `accept_*`: accepted).
//!
//! Cases per reader: `PROPTEST_CASES` (default 256, a few seconds in all).

use proptest::prelude::*;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn read(rel: &str) -> Vec<u8> {
    std::fs::read(root().join(rel)).unwrap()
}

#[derive(Debug, Clone)]
enum Edit {
    Flip(usize, u8),
    Delete(usize, usize),
    Insert(usize, Vec<u8>),
    Duplicate(usize, usize),
    Cut(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Edit::Flip(p, b)),
        (any::<usize>(), 1usize..64).prop_map(|(p, n)| Edit::Delete(p, n)),
        (
            any::<usize>(),
            prop::collection::vec(
                prop_oneof![
                    any::<u8>(),
                    // TOML/JSON punctuation and digits hit the parsers' interesting paths.
                    prop::sample::select(b"[]{}=\",.-+e0123456789\n#'\\".to_vec())
                ],
                1..16
            )
        )
            .prop_map(|(p, v)| Edit::Insert(p, v)),
        (any::<usize>(), 1usize..256).prop_map(|(p, n)| Edit::Duplicate(p, n)),
        any::<usize>().prop_map(Edit::Cut),
    ]
}

fn mutate(seed: &[u8], edits: &[Edit]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for e in edits {
        let at = |p: usize, len: usize| if len == 0 { 0 } else { p % (len + 1) };
        match e {
            Edit::Flip(p, x) if !b.is_empty() => {
                let i = p % b.len();
                b[i] ^= x | 1;
            }
            Edit::Flip(..) => {}
            Edit::Delete(p, n) => {
                let i = at(*p, b.len());
                let j = (i + n).min(b.len());
                b.drain(i..j);
            }
            Edit::Insert(p, v) => {
                let i = at(*p, b.len());
                b.splice(i..i, v.iter().copied());
            }
            Edit::Duplicate(p, n) => {
                let i = at(*p, b.len());
                let j = (i + n).min(b.len());
                let dup = b[i..j].to_vec();
                b.splice(j..j, dup);
            }
            Edit::Cut(p) => {
                let i = at(*p, b.len());
                b.truncate(i);
            }
        }
    }
    b
}

fn cases() -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(256)
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// An error is one line and names the file.
fn one_line_naming(e: &str, file: &Path) {
    assert!(
        !e.contains('\n') || e.lines().count() == 1,
        "multi-line: {e}"
    );
    assert!(
        e.contains(&file.display().to_string()),
        "does not name {}: {e}",
        file.display()
    );
}

// ---------------------------------------------------------------------------------------
// The readers, each as "bytes in, Ok or a one-line error out".

fn params(b: &[u8], f: &Path) -> Result<(), String> {
    qube_plant::Params::from_toml_str(&text(b), f)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

fn scenario(b: &[u8], f: &Path) -> Result<(), String> {
    qube_runtime::scenario::ScenarioFile::from_str(&text(b), f)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

fn campaign(b: &[u8], f: &Path) -> Result<(), String> {
    qube_campaign::Campaign::from_str(&text(b), f)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

fn design(b: &[u8], f: &Path) -> Result<(), String> {
    qube_mpc::spec::DesignSpec::from_toml_str(&text(b), f)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

fn problem(b: &[u8], f: &Path) -> Result<(), String> {
    qube_ocp::fhocp::Problem::from_toml_str(&text(b), f)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

fn trajectory(b: &[u8], f: &Path) -> Result<(), String> {
    qube_ocp::fhocp::Trajectory::from_json(&text(b), f)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

fn device(b: &[u8], f: &Path) -> Result<(), String> {
    qube_hw::DeviceConfig::from_toml_str(&text(b))
        .map(|_| ())
        .map_err(|e| format!("{}: {e}", f.display()))
}

fn artefact(b: &[u8], f: &Path) -> Result<(), String> {
    qube_mpc::ltv::QpArtefact::from_json(&text(b))
        .map(|_| ())
        .map_err(|e| format!("{}: {e}", f.display()))
}

fn mcap_log(b: &[u8], f: &Path) -> Result<(), String> {
    // The log reader, the artefact reader and the recovery all run on the same bytes.
    let d = qube_plant::log::decode(b).map_err(|e| format!("{}: {e}", f.display()))?;
    assert!(d.t.len() <= d.measurements && d.t.len() == d.v_applied.len());
    qube_runtime::control::mpc::read_artefacts_from_mcap(b)
        .map_err(|e| format!("{}: {e}", f.display()))?;
    Ok(())
}

fn csv(b: &[u8], f: &Path) -> Result<(), String> {
    qube_ident::log::read_csv(&text(b))
        .map(|_| ())
        .map_err(|e| format!("{}: {e}", f.display()))
}

type Reader = fn(&[u8], &Path) -> Result<(), String>;

/// (reader, function, seed, where the seed lives: relative paths in it resolve from there).
fn readers() -> Vec<(&'static str, Reader, Vec<u8>, PathBuf)> {
    let mut log = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Lz4))
            .chunk_size(Some(2048))
            .create(&mut log)
            .unwrap();
        let sid = w.add_schema("m", "jsonschema", b"{}").unwrap();
        let m = w
            .add_channel(
                sid,
                qube_plant::log::topic::MEASUREMENT,
                "json",
                &Default::default(),
            )
            .unwrap();
        let c = w
            .add_channel(
                sid,
                qube_plant::log::topic::COMMAND,
                "json",
                &Default::default(),
            )
            .unwrap();
        for k in 0..200u32 {
            for (ch, body) in [
                (
                    m,
                    format!("{{\"t\":{},\"theta\":0.1,\"alpha\":3.1}}", k as f64 * 0.002),
                ),
                (c, "{\"v_applied\":1.0,\"theta_ref\":0.0}".to_string()),
            ] {
                let h = mcap::records::MessageHeader {
                    channel_id: ch,
                    sequence: k,
                    log_time: k as u64,
                    publish_time: k as u64,
                };
                w.write_to_known_channel(&h, body.as_bytes()).unwrap();
            }
        }
        w.attach(&mcap::Attachment {
            log_time: 0,
            create_time: 0,
            name: "notes.json".into(),
            media_type: "application/json".into(),
            data: std::borrow::Cow::Borrowed(b"{\"version\": 1}"),
        })
        .unwrap();
        w.finish().unwrap();
    }
    let csv_seed: String = std::iter::once("t,V,theta,alpha,theta_ref\n".to_string())
        .chain((0..100).map(|k| {
            format!(
                "{},{},{},{},0\n",
                k as f64 * 0.002,
                1.0,
                0.01 * k as f64,
                0.0
            )
        }))
        .collect();
    let here = |rel: &str| root().join(rel);
    vec![
        (
            "params",
            params as Reader,
            qube_plant::Params::default().to_toml().into_bytes(),
            here("params.toml"),
        ),
        (
            "scenario",
            scenario,
            read("scenarios/balance_fd_lqr.toml"),
            here("scenarios/s.toml"),
        ),
        (
            "scenario",
            scenario,
            read("scenarios/swingup_mpc.toml"),
            here("scenarios/s.toml"),
        ),
        (
            "campaign",
            campaign,
            read("scenarios/campaigns/balance_fd_lqr.toml"),
            here("scenarios/campaigns/c.toml"),
        ),
        (
            "design",
            design,
            b"[lqr]\nQ = [1.0, 1.0, 1.0, 1.0]\nR = 1.0\n".to_vec(),
            here("d.toml"),
        ),
        (
            "problem",
            problem,
            qube_ocp::fhocp::Problem::default().to_toml().into_bytes(),
            here("p.toml"),
        ),
        (
            "trajectory",
            trajectory,
            read("scenarios/data/fhocp_default.json"),
            here("t.json"),
        ),
        (
            "device",
            device,
            b"kind = \"hil\"\n[safety]\nv_limit = 10.0\n[hil]\nidentifier = \"0\"\n".to_vec(),
            here("d.toml"),
        ),
        (
            "artefact",
            artefact,
            b"{\"version\": 1, \"t\": [0.1], \"qp\": {\"stages\": []}}".to_vec(),
            here("a.json"),
        ),
        ("mcap", mcap_log, log.into_inner(), here("l.mcap")),
        ("csv", csv, csv_seed.into_bytes(), here("e.csv")),
    ]
}

#[test]
fn every_seed_is_read() {
    // The seeds themselves are the files the mutations start from: readable ones (except the
    // hand-written design/device/artefact snippets, which only need to parse or be refused).
    for (name, r, seed, f) in readers() {
        if let Err(e) = r(&seed, &f) {
            assert!(
                matches!(name, "design" | "device" | "artefact"),
                "seed of {name} refused: {e}"
            );
            one_line_naming(&e, &f);
        }
    }
}

#[test]
fn mutated_files_are_read_or_refused_in_one_line() {
    for (name, r, seed, home) in readers() {
        let file = home.with_file_name("fuzz-input");
        let file = file.as_path();
        let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig {
            cases: cases(),
            failure_persistence: None,
            ..ProptestConfig::default()
        });
        let res = runner.run(&prop::collection::vec(edit(), 1..6), |edits| {
            let b = mutate(&seed, &edits);
            if let Err(e) = r(&b, file) {
                prop_assert!(e.lines().count() <= 1, "{name}: multi-line error: {e}");
                prop_assert!(
                    e.contains("fuzz-input"),
                    "{name}: error without the file: {e}"
                );
            }
            Ok(())
        });
        if let Err(e) = res {
            panic!("reader {name}: {e}");
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), failure_persistence: None, ..ProptestConfig::default() })]

    /// Structured nonsense: any key of the parameter file set to any TOML value.
    #[test]
    fn any_parameter_value(key in prop::sample::select(vec!["Rm", "Km", "mp", "lp", "Jp", "Ts", "Vsat", "Br", "Ks"]),
                           value in prop_oneof![
                               any::<f64>().prop_map(|v| format!("{v:e}")),
                               Just("nan".to_string()), Just("inf".to_string()), Just("-inf".to_string()),
                               Just("\"ten\"".to_string()), Just("[1, 2]".to_string()), Just("{}".to_string()),
                               any::<i64>().prop_map(|v| v.to_string()),
                           ]) {
        let base = qube_plant::Params::default().to_toml();
        let t: String = base
            .lines()
            .map(|l| if l.split('=').next().map(str::trim) == Some(key) { format!("{key} = {value}") } else { l.to_string() })
            .collect::<Vec<_>>()
            .join("\n");
        let f = Path::new("p.toml");
        if let Err(e) = params(t.as_bytes(), f) {
            prop_assert!(e.lines().count() <= 1 && e.contains("p.toml"), "{e}");
        }
    }

    /// Arbitrary bytes as an MCAP log.
    #[test]
    fn arbitrary_bytes_as_mcap(mut b in prop::collection::vec(any::<u8>(), 0..4096), magic in any::<bool>()) {
        if magic {
            b.splice(0..0, mcap::MAGIC.iter().copied());
        }
        let _ = mcap_log(&b, Path::new("x.mcap"));
    }
}

/// The corpus: every file `tests/corpus/<reader>/<outcome>_<what>.<ext>` replayed through its
/// reader. `refuse_` files must be refused (in one line naming the file), `accept_` files
/// read.
#[test]
fn regression_corpus_replays() {
    let dir = root().join("tests/corpus");
    let by_name: std::collections::BTreeMap<&str, Reader> =
        readers().into_iter().map(|(n, r, _, _)| (n, r)).collect();
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let sub = entry.unwrap().path();
        if !sub.is_dir() {
            continue;
        }
        let reader = sub.file_name().unwrap().to_string_lossy().into_owned();
        let r = *by_name
            .get(reader.as_str())
            .unwrap_or_else(|| panic!("tests/corpus/{reader}: no such reader"));
        for f in std::fs::read_dir(&sub).unwrap() {
            let f = f.unwrap().path();
            let name = f.file_name().unwrap().to_string_lossy().into_owned();
            let b = std::fs::read(&f).unwrap();
            let got = r(&b, &f);
            if name.starts_with("refuse_") {
                let e = got.expect_err(&format!("{} was accepted", f.display()));
                one_line_naming(&e, &f);
            } else if name.starts_with("accept_") {
                got.unwrap_or_else(|e| panic!("{} refused: {e}", f.display()));
            } else {
                panic!("{}: name it refuse_* or accept_*", f.display());
            }
            seen += 1;
        }
    }
    assert!(seen >= 5, "{seen} corpus files");
}
