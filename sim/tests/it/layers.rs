//! The core's modules depend on each other in one direction: each uses only the modules
//! listed before it in `LAYERS` (read from the sources, so a new `crate::` reference that
//! points upwards, or a new module left out of the list, fails here).

/// From the bottom up. `lib` (the facade) may use everything.
const LAYERS: &[&str] = &[
    "error",
    "math",
    "bounds",
    "spec",
    "scalar",
    "result",
    "friction",
    "linearize",
    "model",
    "linear",
    "integrate",
    "profile",
    "sensors",
    "runner",
    "database",
    "planner",
    "footprint",
    "simulate",
    "fit",
    "schema",
];

/// The modules a source file names as `crate::<module>`.
fn uses(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for (i, _) in text.match_indices("crate::") {
        let rest = &text[i + "crate::".len()..];
        let name: String = rest
            .chars()
            .take_while(|c| c.is_ascii_lowercase() || *c == '_')
            .collect();
        // `crate::Result` and the like are the facade's re-exports of `error`.
        let name = if name.is_empty() {
            "error".into()
        } else {
            name
        };
        if !out.contains(&name) {
            out.push(name);
        }
    }
    out
}

/// A module's source: its file, or every file of its directory.
fn source(path: &std::path::Path) -> String {
    if path.is_dir() {
        let mut files: Vec<_> = std::fs::read_dir(path)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        files.sort();
        files
            .iter()
            .map(|f| std::fs::read_to_string(f).unwrap())
            .collect()
    } else {
        std::fs::read_to_string(path).unwrap()
    }
}

#[test]
fn modules_depend_on_each_other_in_one_direction() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut seen = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let module = path.file_stem().unwrap().to_str().unwrap().to_string();
        if module == "lib" {
            continue;
        }
        let level = LAYERS
            .iter()
            .position(|m| *m == module)
            .unwrap_or_else(|| panic!("module {module} is not in LAYERS"));
        for used in uses(&source(&path)) {
            if used == module {
                continue;
            }
            let at = LAYERS
                .iter()
                .position(|m| *m == used)
                .unwrap_or_else(|| panic!("{module} uses unknown module {used}"));
            assert!(
                at < level,
                "{module} uses {used}, which is above it in LAYERS"
            );
        }
        seen.push(module);
    }
    assert_eq!(
        seen.len(),
        LAYERS.len(),
        "every listed module exists: {seen:?}"
    );
}

/// The integrator's files, from the bottom up, as diffsol splits its solvers: what every
/// method shares, the Jacobian, the LU, each method, the switch of `auto`; `mod.rs` (the
/// driver and event location) uses them all.
const INTEGRATE: &[&str] = &["ode", "jacobian", "lu", "dopri5", "rodas4", "stiffness"];

/// The sibling files a file of a directory module names (`super::<file>` or
/// `crate::integrate::<file>`).
fn sibling_uses(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for prefix in ["super::", "crate::integrate::"] {
        for (i, _) in text.match_indices(prefix) {
            let name: String = text[i + prefix.len()..]
                .chars()
                .take_while(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || *c == '_')
                .collect();
            if INTEGRATE.contains(&name.as_str()) && !out.contains(&name) {
                out.push(name);
            }
        }
    }
    out
}

#[test]
fn the_integrators_files_depend_on_each_other_in_one_direction() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/integrate");
    let mut seen = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let file = path.file_stem().unwrap().to_str().unwrap().to_string();
        if file == "mod" {
            continue;
        }
        let level = INTEGRATE
            .iter()
            .position(|m| *m == file)
            .unwrap_or_else(|| panic!("integrate/{file}.rs is not in INTEGRATE"));
        let text = std::fs::read_to_string(&path).unwrap();
        for used in sibling_uses(&text) {
            let at = INTEGRATE.iter().position(|m| *m == used).unwrap();
            assert!(
                at <= level,
                "integrate/{file}.rs uses {used}, which is above it in INTEGRATE"
            );
        }
        seen.push(file);
    }
    assert_eq!(
        seen.len(),
        INTEGRATE.len(),
        "every listed file exists: {seen:?}"
    );
}
