//! The workspace as cargo sees it: `cargo metadata` for the members' targets (where tests
//! live) and for every locked package with its licence and dependencies (the SOUP list).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

use serde::Deserialize;

use super::RiskError;

/// A cargo target of a package.
#[derive(Clone, Debug, Deserialize)]
pub struct Target {
    /// Target name (`safety-qp`, `faults`, `usvla`).
    pub name: String,
    /// `lib`, `bin`, `test`, `bench`, ...
    pub kind: Vec<String>,
    /// Root source file.
    pub src_path: PathBuf,
}

impl Target {
    /// The crate name rustc gives it (dashes as underscores).
    pub fn crate_name(&self) -> String {
        self.name.replace('-', "_")
    }

    /// Whether it is of this kind (`lib` also matches `rlib`, `cdylib` and the like).
    pub fn is(&self, kind: &str) -> bool {
        self.kind
            .iter()
            .any(|k| k == kind || (kind == "lib" && k.ends_with("lib")))
    }
}

/// A dependency as a package's manifest declares it.
#[derive(Clone, Debug, Deserialize)]
pub struct Dependency {
    /// The package depended on.
    pub name: String,
    /// `None` for normal, `dev` or `build`.
    pub kind: Option<String>,
    /// Where it comes from; `None` for a path dependency.
    pub source: Option<String>,
}

/// A package of the resolved graph.
#[derive(Clone, Debug, Deserialize)]
pub struct Package {
    /// cargo's package id.
    pub id: String,
    /// Name.
    pub name: String,
    /// Version.
    pub version: String,
    /// SPDX licence expression, if declared.
    pub license: Option<String>,
    /// Licence file, if declared instead.
    pub license_file: Option<String>,
    /// The package's own one-line description.
    pub description: Option<String>,
    /// Registry or git source; `None` for a path package.
    pub source: Option<String>,
    /// Its `Cargo.toml`.
    pub manifest_path: PathBuf,
    /// Its targets.
    pub targets: Vec<Target>,
    /// What it declares it depends on.
    pub dependencies: Vec<Dependency>,
}

impl Package {
    /// The directory of its manifest.
    pub fn dir(&self) -> &Path {
        self.manifest_path.parent().unwrap_or(Path::new("."))
    }
}

#[derive(Deserialize)]
struct DepKind {
    kind: Option<String>,
}

#[derive(Deserialize)]
struct NodeDep {
    pkg: String,
    dep_kinds: Vec<DepKind>,
}

#[derive(Deserialize)]
struct Node {
    id: String,
    deps: Vec<NodeDep>,
}

#[derive(Deserialize)]
struct Resolve {
    nodes: Vec<Node>,
}

#[derive(Deserialize)]
struct Metadata {
    packages: Vec<Package>,
    workspace_members: Vec<String>,
    workspace_root: PathBuf,
    resolve: Option<Resolve>,
}

/// A resolved dependency of a package.
#[derive(Clone, Debug)]
pub struct Edge {
    /// The id of the package depended on.
    pub to: String,
    /// The kinds of the dependency: `None` normal, `dev`, `build`.
    pub kinds: Vec<Option<String>>,
}

/// The workspace: its members and, when loaded with dependencies, every resolved package.
#[derive(Debug)]
pub struct Workspace {
    /// The workspace root directory.
    pub root: PathBuf,
    /// Every package loaded (members only, or the whole graph).
    pub packages: Vec<Package>,
    /// Ids of the members.
    pub members: BTreeSet<String>,
    /// Resolved dependency edges by the id of the package that depends.
    pub edges: BTreeMap<String, Vec<Edge>>,
}

impl Workspace {
    /// Runs `cargo metadata` on the workspace at `root`: `with_dependencies` resolves the whole
    /// locked graph with every feature (it may need the registry to fetch manifests),
    /// otherwise only the members are read.
    pub fn load(root: &Path, with_dependencies: bool) -> Result<Self, RiskError> {
        let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
        let mut command = Command::new(cargo);
        command
            .args(["metadata", "--format-version", "1", "--locked"])
            .arg("--manifest-path")
            .arg(root.join("Cargo.toml"));
        if with_dependencies {
            command.arg("--all-features");
        } else {
            command.arg("--no-deps");
        }
        let output = command.output().map_err(|e| RiskError::Cargo {
            reason: format!("cannot run cargo metadata: {e}"),
        })?;
        if !output.status.success() {
            let stderr = String::from_utf8_lossy(&output.stderr);
            let reason = stderr
                .lines()
                .find(|l| l.starts_with("error"))
                .unwrap_or("cargo metadata failed")
                .to_string();
            return Err(RiskError::Cargo { reason });
        }
        Self::from_json(&output.stdout)
    }

    /// Parses `cargo metadata --format-version 1` output.
    pub fn from_json(json: &[u8]) -> Result<Self, RiskError> {
        let metadata: Metadata = serde_json::from_slice(json).map_err(|e| RiskError::Cargo {
            reason: format!("unexpected cargo metadata output: {e}"),
        })?;
        let edges = metadata
            .resolve
            .map(|r| {
                r.nodes
                    .into_iter()
                    .map(|n| {
                        let deps = n.deps.into_iter().map(|d| Edge {
                            to: d.pkg,
                            kinds: d.dep_kinds.into_iter().map(|k| k.kind).collect(),
                        });
                        (n.id, deps.collect())
                    })
                    .collect()
            })
            .unwrap_or_default();
        Ok(Self {
            root: metadata.workspace_root,
            packages: metadata.packages,
            members: metadata.workspace_members.into_iter().collect(),
            edges,
        })
    }

    /// The member package called `name`.
    pub fn member(&self, name: &str) -> Option<&Package> {
        self.packages
            .iter()
            .find(|p| p.name == name && self.members.contains(&p.id))
    }

    /// The member packages.
    pub fn member_packages(&self) -> impl Iterator<Item = &Package> {
        self.packages
            .iter()
            .filter(|p| self.members.contains(&p.id))
    }
}
