//! Bad scenario files give one-line errors naming the file and the key.

use qube_runtime::scenario::ScenarioFile;
use std::path::Path;

fn err(text: &str) -> String {
    match ScenarioFile::from_str(text, Path::new("bad.toml")) {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => {
            let s = e.to_string();
            assert!(s.starts_with("bad.toml: "), "{s}");
            assert!(!s.contains('\n'), "multi-line: {s}");
            s
        }
    }
}

const OK: &str = r#"
duration_s = 5.0
[controller.swingup]
kind = "energy"
[controller.stabiliser]
kind = "lqr"
"#;

#[test]
fn good_file_loads() {
    let sf = ScenarioFile::from_str(OK, Path::new("ok.toml")).unwrap();
    assert_eq!(sf.name(), "ok");
    assert_eq!(sf.n_ticks(), 2500);
}

#[test]
fn errors_name_the_key() {
    assert!(err(&format!("{OK}\nbogus = 1\n")).contains("bogus"));
    assert!(err(&OK.replace("duration_s = 5.0", "duration_s = -1.0")).contains("duration_s"));
    assert!(err(&OK.replace("kind = \"lqr\"", "kind = \"lqr\"\nqq = [1.0]")).contains("qq"));
    assert!(
        err(&format!("{OK}\n[supervisor]\ncatch_angle_deg = 45.0\n")).contains("fall_angle_deg")
    );
    assert!(err(&format!("{OK}\n[safety]\nvsat = 24.0\n")).contains("vsat"));
    assert!(err(&format!(
        "{OK}\n[reference]\nkind = \"square\"\namplitude = 0.1\nperiod_s = 0.0\n"
    ))
    .contains("period_s"));
    assert!(err(&format!("{OK}\n[plant.overrides]\nmp = -1.0\n")).contains("mp"));
    let sines = "\n[reference_sines]\nfreqs_hz = [0.5, 1.0]\nsegment_s = 20.0\n";
    let e = err(&format!("{OK}{sines}amplitudes = [0.1]\n"));
    assert!(
        e.contains("[reference_sines]") && e.contains("amplitudes"),
        "{e}"
    );
    let e = err(&format!("{OK}{sines}"));
    assert!(
        e.contains("[reference_sines]") && e.contains("amplitude"),
        "{e}"
    );
    assert!(err(&format!(
        "{OK}\n[plant.device]\nkind = \"sim\"\nsubsteps = 0\n"
    ))
    .contains("substeps"));
    assert!(err(&OK.replace("[controller.swingup]\nkind = \"energy\"\n", "")).contains("swingup"));
    assert!(err(&format!(
        "{OK}\n[controller.estimator]\nkind = \"kalman\"\n"
    ))
    .contains("estimator"));
    assert!(err(&OK.replace(
        "kind = \"energy\"",
        "kind = \"replay\"\nfile = \"nope.json\""
    ))
    .contains("nope.json"));
    assert!(
        err(&OK.replace("kind = \"lqr\"", "kind = \"lqr_pid\"\npid = { kp = 1.0 }")).contains("kp")
    );
}
