//! The server's modules import each other in one direction (issue 34): no module uses a
//! module that uses it back, directly or through others. Read from the sources: a
//! `crate::<module>` path in code (not in comments) is a use; a directory module is its files.

use std::collections::{BTreeMap, BTreeSet};

fn modules() -> BTreeMap<String, BTreeSet<String>> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut text: BTreeMap<String, String> = BTreeMap::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_stem().unwrap().to_str().unwrap().to_string();
        let files: Vec<std::path::PathBuf> = if path.is_dir() {
            std::fs::read_dir(&path)
                .unwrap()
                .map(|e| e.unwrap().path())
                .collect()
        } else {
            vec![path]
        };
        let entry = text.entry(name).or_default();
        for f in files {
            entry.push_str(&std::fs::read_to_string(f).unwrap());
        }
    }
    let names: BTreeSet<String> = text.keys().cloned().collect();
    text.iter()
        .map(|(name, src)| {
            let mut used = BTreeSet::new();
            for line in src.lines().filter(|l| !l.trim_start().starts_with("//")) {
                for (i, _) in line.match_indices("crate::") {
                    let m: String = line[i + "crate::".len()..]
                        .chars()
                        .take_while(|c| c.is_ascii_lowercase() || *c == '_')
                        .collect();
                    if names.contains(&m) && &m != name {
                        used.insert(m);
                    }
                }
            }
            (name.clone(), used)
        })
        .collect()
}

/// A path of uses from `from` back to itself, if there is one.
fn cycle_through(g: &BTreeMap<String, BTreeSet<String>>, from: &str) -> Option<Vec<String>> {
    let mut stack = vec![(from.to_string(), vec![from.to_string()])];
    let mut seen = BTreeSet::new();
    while let Some((m, path)) = stack.pop() {
        for u in &g[&m] {
            if u == from {
                let mut p = path.clone();
                p.push(u.clone());
                return Some(p);
            }
            if seen.insert(u.clone()) {
                let mut p = path.clone();
                p.push(u.clone());
                stack.push((u.clone(), p));
            }
        }
    }
    None
}

#[test]
fn the_servers_modules_import_each_other_in_one_direction() {
    let g = modules();
    assert!(g.len() > 20, "read the modules: {:?}", g.keys());
    assert!(g["service"].contains("state"), "the reader sees uses");
    for m in g.keys() {
        if let Some(cycle) = cycle_through(&g, m) {
            panic!("import circle: {}", cycle.join(" -> "));
        }
    }
}
