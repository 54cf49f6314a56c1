//! The list of software of unknown provenance (IEC 62304 "SOUP", clauses 5.3.3 and 8.1.2):
//! every package of `Cargo.lock` with its version, licence, source, what pulls it in, and for
//! the workspace's direct dependencies what it is used for (from `safety/soup-purposes.toml`).
//!
//! The list is generated, never written by hand; CI regenerates it and fails on any drift from
//! the committed `safety/soup.md`.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::fmt::Write as _;
use std::path::Path;

use serde::Deserialize;

use super::RiskError;
use super::workspace::Workspace;

/// The committed purposes of the direct dependencies.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Purposes {
    /// Direct dependency name to what the workspace uses it for.
    pub purpose: BTreeMap<String, String>,
}

impl Purposes {
    /// Reads `safety/soup-purposes.toml`.
    pub fn load(path: &Path) -> Result<Self, RiskError> {
        let text = std::fs::read_to_string(path).map_err(|e| RiskError::Read {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        toml::from_str(&text).map_err(|e| RiskError::Parse {
            path: path.display().to_string(),
            reason: e.message().replace('\n', " "),
        })
    }
}

/// Where a package ends up.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Role {
    /// Linked into a shipped binary (with every feature on).
    Product,
    /// Runs only at build time (build scripts, procedural macros' build).
    Build,
    /// Used only by tests and benchmarks.
    Test,
}

impl Role {
    fn name(self) -> &'static str {
        match self {
            Self::Product => "product",
            Self::Build => "build",
            Self::Test => "test",
        }
    }
}

/// Ids reachable from the members over edges of the given kinds (`None` is normal).
fn closure(workspace: &Workspace, kinds: &[Option<&str>]) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut queue: VecDeque<&str> = workspace.members.iter().map(String::as_str).collect();
    while let Some(id) = queue.pop_front() {
        for edge in workspace.edges.get(id).into_iter().flatten() {
            let followed = edge.kinds.iter().any(|k| kinds.contains(&k.as_deref()));
            if followed && seen.insert(edge.to.clone()) {
                queue.push_back(&edge.to);
            }
        }
    }
    seen
}

/// The markdown SOUP list of a workspace loaded with its dependencies. Fails when a direct
/// dependency has no purpose, or a purpose names something that is not a direct dependency.
pub fn soup_markdown(workspace: &Workspace, purposes: &Purposes) -> Result<String, RiskError> {
    let direct: BTreeSet<&str> = workspace
        .member_packages()
        .flat_map(|p| p.dependencies.iter())
        .filter(|d| d.source.is_some())
        .map(|d| d.name.as_str())
        .collect();
    let missing: Vec<&str> = direct
        .iter()
        .copied()
        .filter(|d| !purposes.purpose.contains_key(*d))
        .collect();
    let stale: Vec<&str> = purposes
        .purpose
        .keys()
        .map(String::as_str)
        .filter(|p| !direct.contains(p))
        .collect();
    if !missing.is_empty() || !stale.is_empty() {
        return Err(RiskError::Soup {
            reason: format!(
                "safety/soup-purposes.toml lacks a purpose for [{}] and names non-dependencies [{}]",
                missing.join(", "),
                stale.join(", ")
            ),
        });
    }
    let product = closure(workspace, &[None]);
    let build = closure(workspace, &[None, Some("build")]);
    let role = |id: &str| {
        if product.contains(id) {
            Role::Product
        } else if build.contains(id) {
            Role::Build
        } else {
            Role::Test
        }
    };
    // Which direct dependencies pull each package in.
    let by_name: BTreeMap<&str, Vec<&str>> =
        workspace.packages.iter().fold(BTreeMap::new(), |mut m, p| {
            m.entry(p.name.as_str()).or_default().push(p.id.as_str());
            m
        });
    let mut pulled_in_by: BTreeMap<&str, BTreeSet<&str>> = BTreeMap::new();
    for name in &direct {
        for id in by_name.get(name).into_iter().flatten() {
            let mut queue = VecDeque::from([*id]);
            let mut seen = BTreeSet::from([*id]);
            while let Some(at) = queue.pop_front() {
                for edge in workspace.edges.get(at).into_iter().flatten() {
                    if seen.insert(edge.to.as_str()) {
                        queue.push_back(&edge.to);
                        pulled_in_by
                            .entry(edge.to.as_str())
                            .or_default()
                            .insert(name);
                    }
                }
            }
        }
    }
    let mut packages: Vec<_> = workspace
        .packages
        .iter()
        .filter(|p| !workspace.members.contains(&p.id))
        .collect();
    packages.sort_by(|a, b| (&a.name, &a.version).cmp(&(&b.name, &b.version)));
    let counts = |r: Role| packages.iter().filter(|p| role(&p.id) == r).count();
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# Software of unknown provenance (IEC 62304)\n\n\
         Generated by `usvla safety soup` from `Cargo.lock` and `cargo metadata --all-features`; \
         do not edit by hand. CI regenerates it and fails when it differs from this file. \
         Purposes of direct dependencies come from `safety/soup-purposes.toml`.\n\n\
         {} packages: {} direct dependencies of the workspace; {} linked into the product \
         (with every feature), {} at build time only, {} for tests and benchmarks only.\n",
        packages.len(),
        direct.len(),
        counts(Role::Product),
        counts(Role::Build),
        counts(Role::Test),
    );
    out.push_str("| Package | Version | Licence | Source | Role | Used for |\n");
    out.push_str("|---|---|---|---|---|---|\n");
    for p in packages {
        let licence = match (&p.license, &p.license_file) {
            (Some(l), _) => l.clone(),
            (None, Some(f)) => format!("see {f}"),
            (None, None) => "**none declared**".to_string(),
        };
        let source = match p.source.as_deref() {
            Some("registry+https://github.com/rust-lang/crates.io-index") => "crates.io".into(),
            Some(s) => s.to_string(),
            None => "path".into(),
        };
        let used_for = match purposes.purpose.get(&p.name) {
            Some(purpose) => purpose.clone(),
            None => {
                let via: Vec<&str> = pulled_in_by
                    .get(p.id.as_str())
                    .map(|s| s.iter().copied().collect())
                    .unwrap_or_default();
                let shown = via.iter().take(4).copied().collect::<Vec<_>>().join(", ");
                let more = via.len().saturating_sub(4);
                let via = match (via.is_empty(), more) {
                    (true, _) => "a member".to_string(),
                    (false, 0) => shown,
                    (false, n) => format!("{shown} and {n} more"),
                };
                let description = p.description.as_deref().unwrap_or("no description");
                format!(
                    "via {via}: {}",
                    description.split_whitespace().collect::<Vec<_>>().join(" ")
                )
            }
        };
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} |",
            cell(&p.name),
            cell(&p.version),
            cell(&licence),
            cell(&source),
            role(&p.id).name(),
            cell(&used_for)
        );
    }
    Ok(out)
}

/// Text safe inside a markdown table cell.
pub fn cell(text: &str) -> String {
    text.replace('|', "\\|").replace(['\n', '\r'], " ")
}

/// Compares a generated list with the committed one: `Ok` when equal, else a one-line
/// summary of the drift.
pub fn drift(committed: &str, generated: &str) -> Result<(), String> {
    if committed == generated {
        return Ok(());
    }
    let old: BTreeSet<&str> = committed.lines().collect();
    let new: BTreeSet<&str> = generated.lines().collect();
    let added = new.difference(&old).count();
    let removed = old.difference(&new).count();
    let first = new
        .difference(&old)
        .next()
        .or_else(|| old.difference(&new).next())
        .map(|l| l.chars().take(80).collect::<String>())
        .unwrap_or_default();
    Err(format!(
        "{added} lines added and {removed} removed (first: {first:?})"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Metadata of a member `app` with a direct dependency `a` (normal), which pulls in `b`,
    /// and a dev-dependency `t`.
    fn workspace() -> Workspace {
        let json = serde_json::json!({
            "workspace_root": "/w",
            "workspace_members": ["app 0.1.0 (path+file:///w/app)"],
            "packages": [
                {"id": "app 0.1.0 (path+file:///w/app)", "name": "app", "version": "0.1.0",
                 "license": "Apache-2.0", "license_file": null, "description": null, "source": null,
                 "manifest_path": "/w/app/Cargo.toml", "targets": [],
                 "dependencies": [
                    {"name": "a", "kind": null, "source": "registry+https://github.com/rust-lang/crates.io-index"},
                    {"name": "t", "kind": "dev", "source": "registry+https://github.com/rust-lang/crates.io-index"}]},
                {"id": "a 1.0.0", "name": "a", "version": "1.0.0", "license": "MIT",
                 "license_file": null, "description": "A | crate", "manifest_path": "/r/a/Cargo.toml",
                 "source": "registry+https://github.com/rust-lang/crates.io-index",
                 "targets": [], "dependencies": []},
                {"id": "b 2.0.0", "name": "b", "version": "2.0.0", "license": null,
                 "license_file": "LICENSE", "description": "B\n does things", "manifest_path": "/r/b/Cargo.toml",
                 "source": "registry+https://github.com/rust-lang/crates.io-index",
                 "targets": [], "dependencies": []},
                {"id": "t 0.3.0", "name": "t", "version": "0.3.0", "license": null,
                 "license_file": null, "description": null, "manifest_path": "/r/t/Cargo.toml",
                 "source": "git+https://example.org/t", "targets": [], "dependencies": []}
            ],
            "resolve": {"nodes": [
                {"id": "app 0.1.0 (path+file:///w/app)", "deps": [
                    {"pkg": "a 1.0.0", "dep_kinds": [{"kind": null}]},
                    {"pkg": "t 0.3.0", "dep_kinds": [{"kind": "dev"}]}]},
                {"id": "a 1.0.0", "deps": [{"pkg": "b 2.0.0", "dep_kinds": [{"kind": null}]}]},
                {"id": "b 2.0.0", "deps": []},
                {"id": "t 0.3.0", "deps": []}
            ]}
        });
        Workspace::from_json(json.to_string().as_bytes()).unwrap()
    }

    fn purposes(pairs: &[(&str, &str)]) -> Purposes {
        Purposes {
            purpose: pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect(),
        }
    }

    #[test]
    fn every_locked_package_is_listed_with_licence_role_and_use() {
        let md = soup_markdown(
            &workspace(),
            &purposes(&[("a", "Numbers."), ("t", "Tests.")]),
        )
        .unwrap();
        assert!(md.contains("3 packages: 2 direct dependencies"), "{md}");
        assert!(
            md.contains("| a | 1.0.0 | MIT | crates.io | product | Numbers. |"),
            "{md}"
        );
        assert!(
            md.contains("| b | 2.0.0 | see LICENSE | crates.io | product | via a: B does things |"),
            "{md}"
        );
        assert!(
            md.contains(
                "| t | 0.3.0 | **none declared** | git+https://example.org/t | test | Tests. |"
            ),
            "{md}"
        );
        assert!(!md.contains("| app |"), "members are not SOUP: {md}");
    }

    #[test]
    fn a_direct_dependency_without_a_purpose_or_a_stale_purpose_is_refused() {
        let e = soup_markdown(&workspace(), &purposes(&[("a", "x"), ("gone", "y")])).unwrap_err();
        let e = e.to_string();
        assert!(
            e.contains("[t]") && e.contains("[gone]") && !e.contains('\n'),
            "{e}"
        );
    }

    #[test]
    fn drift_is_summarised_in_one_line() {
        assert!(drift("a\nb\n", "a\nb\n").is_ok());
        let e = drift("a\nb\n", "a\nc\nd\n").unwrap_err();
        assert!(e.starts_with("2 lines added and 1 removed"), "{e}");
        assert!(!e.contains('\n'), "{e}");
    }
}
