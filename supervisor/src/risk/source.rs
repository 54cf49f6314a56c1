//! Finds a named item or test in Rust source by parsing it (`syn`), following `mod x;`
//! declarations to their files as rustc does (`x.rs`, `x/mod.rs`, `#[path]`).
//!
//! It answers "is there such an item", not "does it compile": `cfg` attributes are not
//! evaluated, and an item a macro generates is found only where the macro is `proptest!`-like
//! (its tokens spell `fn name`).

use std::path::{Path, PathBuf};

use proc_macro2::{TokenStream, TokenTree};
use syn::{ImplItem, Item, TraitItem, Type};

/// A module being searched: its items and where its `mod x;` children live.
struct Module {
    /// The file that holds the module (for messages and `#[path]`).
    file: PathBuf,
    /// The directory in which `mod x;` finds `x.rs` or `x/mod.rs`.
    child_dir: PathBuf,
    items: Vec<Item>,
}

impl Module {
    /// The module of a whole file. A crate root (`lib.rs`, `main.rs`, or `is_crate_root`) or a
    /// `mod.rs` keeps its children beside it; another file `a.rs` keeps them in `a/`.
    fn of_file(file: &Path, is_crate_root: bool) -> Result<Self, String> {
        let text = std::fs::read_to_string(file)
            .map_err(|e| format!("cannot read {}: {e}", file.display()))?;
        let parsed =
            syn::parse_file(&text).map_err(|e| format!("cannot parse {}: {e}", file.display()))?;
        let dir = file.parent().unwrap_or(Path::new(".")).to_path_buf();
        let keeps_children_beside = file
            .file_name()
            .is_some_and(|n| n == "mod.rs" || n == "lib.rs" || n == "main.rs");
        let child_dir = if is_crate_root || keeps_children_beside {
            dir
        } else {
            dir.join(file.file_stem().unwrap_or_default())
        };
        Ok(Self {
            file: file.to_path_buf(),
            child_dir,
            items: parsed.items,
        })
    }

    /// The submodule `name`, inline or in its own file.
    fn submodule(&self, name: &str) -> Option<Result<Self, String>> {
        self.items.iter().find_map(|item| match item {
            Item::Mod(m) if m.ident == name => Some(match &m.content {
                Some((_, items)) => Ok(Self {
                    file: self.file.clone(),
                    child_dir: self.child_dir.join(name),
                    items: items.clone(),
                }),
                None => self.module_file(m).and_then(|f| Self::of_file(&f, false)),
            }),
            _ => None,
        })
    }

    /// The file of `mod x;`: its `#[path]` (relative to this file's directory), else
    /// `x.rs` or `x/mod.rs` in the child directory.
    fn module_file(&self, m: &syn::ItemMod) -> Result<PathBuf, String> {
        for attr in &m.attrs {
            if attr.path().is_ident("path")
                && let syn::Meta::NameValue(nv) = &attr.meta
                && let syn::Expr::Lit(syn::ExprLit {
                    lit: syn::Lit::Str(s),
                    ..
                }) = &nv.value
            {
                let dir = self.file.parent().unwrap_or(Path::new("."));
                return Ok(dir.join(s.value()));
            }
        }
        let name = m.ident.to_string();
        let flat = self.child_dir.join(format!("{name}.rs"));
        let nested = self.child_dir.join(&name).join("mod.rs");
        if flat.is_file() {
            Ok(flat)
        } else if nested.is_file() {
            Ok(nested)
        } else {
            Err(format!(
                "{} declares `mod {name};` but neither {} nor {} exists",
                self.file.display(),
                flat.display(),
                nested.display()
            ))
        }
    }

    /// Descends through the leading segments that name modules; returns the innermost module
    /// and the segments left.
    fn descend<'a>(self, segments: &'a [&'a str]) -> Result<(Self, &'a [&'a str]), String> {
        let mut module = self;
        let mut rest = segments;
        while rest.len() > 1 {
            match module.submodule(rest[0]) {
                Some(sub) => module = sub?,
                None => break,
            }
            rest = &rest[1..];
        }
        Ok((module, rest))
    }
}

/// The identifier an item declares, for the kinds a control can name.
fn declared_name(item: &Item) -> Option<String> {
    Some(match item {
        Item::Fn(i) => i.sig.ident.to_string(),
        Item::Struct(i) => i.ident.to_string(),
        Item::Enum(i) => i.ident.to_string(),
        Item::Union(i) => i.ident.to_string(),
        Item::Trait(i) => i.ident.to_string(),
        Item::Type(i) => i.ident.to_string(),
        Item::Const(i) => i.ident.to_string(),
        Item::Static(i) => i.ident.to_string(),
        Item::Mod(i) => i.ident.to_string(),
        Item::Macro(i) => i.ident.as_ref()?.to_string(),
        _ => return None,
    })
}

/// The last path segment of an impl's self type (`impl<T> Foo<T>` gives `Foo`).
fn self_type_name(ty: &Type) -> Option<String> {
    match ty {
        Type::Path(p) => p.path.segments.last().map(|s| s.ident.to_string()),
        _ => None,
    }
}

/// Whether `owner::member` exists in the module: an associated item of an impl of `owner` or
/// of the trait `owner`, a variant of the enum `owner`, or a field of the struct `owner`.
fn has_member(module: &Module, owner: &str, member: &str) -> bool {
    module.items.iter().any(|item| match item {
        Item::Impl(i) if self_type_name(&i.self_ty).as_deref() == Some(owner) => {
            i.items.iter().any(|it| match it {
                ImplItem::Fn(f) => f.sig.ident == member,
                ImplItem::Const(c) => c.ident == member,
                ImplItem::Type(t) => t.ident == member,
                _ => false,
            })
        }
        Item::Trait(t) if t.ident == owner => t.items.iter().any(|it| match it {
            TraitItem::Fn(f) => f.sig.ident == member,
            TraitItem::Const(c) => c.ident == member,
            TraitItem::Type(t) => t.ident == member,
            _ => false,
        }),
        Item::Enum(e) if e.ident == owner => e.variants.iter().any(|v| v.ident == member),
        Item::Struct(s) if s.ident == owner => s
            .fields
            .iter()
            .any(|f| f.ident.as_ref().is_some_and(|i| i == member)),
        _ => false,
    })
}

/// Checks that `file` (a source file, not necessarily a crate root) declares the item
/// `path` (`name`, `module::name` or `Type::member`, modules first).
pub fn find_item(file: &Path, path: &str) -> Result<(), String> {
    let segments: Vec<&str> = path.split("::").collect();
    if segments.iter().any(|s| s.is_empty()) {
        return Err(format!("{path:?} is not an item path"));
    }
    let (module, rest) = Module::of_file(file, false)?.descend(&segments)?;
    let found = match rest {
        [name] => module
            .items
            .iter()
            .any(|i| declared_name(i).as_deref() == Some(*name)),
        [owner, member] => has_member(&module, owner, member),
        _ => false,
    };
    if found {
        Ok(())
    } else {
        Err(format!("{} has no item {path}", file.display()))
    }
}

/// Whether a macro's tokens define a test `fn name` (as `proptest!` does).
fn macro_defines_fn(tokens: &TokenStream, name: &str) -> bool {
    let mut previous_was_fn = false;
    for tree in tokens.clone() {
        match &tree {
            TokenTree::Ident(ident) if previous_was_fn && ident == name => return true,
            TokenTree::Ident(ident) => previous_was_fn = ident == "fn",
            TokenTree::Group(group) if macro_defines_fn(&group.stream(), name) => return true,
            _ => previous_was_fn = false,
        }
    }
    false
}

/// Checks that the test crate rooted at `crate_root` has the test `path` (`module::name`):
/// a function with a `#[test]`-like attribute, or one defined inside a macro such as
/// `proptest!`.
pub fn find_test(crate_root: &Path, path: &str) -> Result<(), String> {
    let segments: Vec<&str> = path.split("::").collect();
    if segments.iter().any(|s| s.is_empty()) {
        return Err(format!("{path:?} is not a test path"));
    }
    let (module, rest) = Module::of_file(crate_root, true)?.descend(&segments)?;
    let found = match rest {
        [name] => module.items.iter().any(|item| match item {
            Item::Fn(f) => {
                f.sig.ident == name
                    && f.attrs
                        .iter()
                        .any(|a| a.path().segments.last().is_some_and(|s| s.ident == "test"))
            }
            Item::Macro(m) => macro_defines_fn(&m.mac.tokens, name),
            _ => false,
        }),
        _ => false,
    };
    if found {
        Ok(())
    } else {
        Err(format!(
            "the crate rooted at {} has no test {path}",
            crate_root.display()
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small crate on disk: `lib.rs` with an inline module, a file module and a `#[path]`
    /// module.
    fn crate_on_disk() -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        let src = dir.path().join("src");
        std::fs::create_dir_all(src.join("outer")).unwrap();
        std::fs::write(
            src.join("lib.rs"),
            "pub mod outer;\n#[cfg(test)]\n#[path = \"elsewhere.rs\"]\nmod driver_tests;\n\
             pub struct Guard { pub limit: f64 }\nimpl Guard { pub fn check(&self) {} }\n\
             pub enum Verdict { Pass, Fail }\npub trait Check { fn run(&self); }\n\
             #[cfg(test)]\nmod tests {\n    #[test]\n    fn inline_test() {}\n    fn helper() {}\n\
             proptest::proptest! {\n        #[test]\n        fn generated(x in 0..3) {}\n    }\n}\n",
        )
        .unwrap();
        std::fs::write(
            src.join("outer.rs"),
            "pub mod inner;\npub fn outer_fn() {}\n",
        )
        .unwrap();
        std::fs::write(src.join("outer/inner.rs"), "pub const DEEP: u8 = 1;\n").unwrap();
        std::fs::write(src.join("elsewhere.rs"), "#[test]\nfn moved() {}\n").unwrap();
        dir
    }

    #[test]
    fn items_are_found_through_modules_impls_fields_variants_and_traits() {
        let dir = crate_on_disk();
        let lib = dir.path().join("src/lib.rs");
        for path in [
            "Guard",
            "Guard::check",
            "Guard::limit",
            "Verdict::Fail",
            "Check::run",
            "outer::outer_fn",
            "outer::inner::DEEP",
        ] {
            find_item(&lib, path).unwrap_or_else(|e| panic!("{path}: {e}"));
        }
        let outer = dir.path().join("src/outer.rs");
        find_item(&outer, "inner::DEEP").unwrap();
        for path in [
            "Guard::missing",
            "Nothing",
            "outer::inner::SHALLOW",
            "a::::b",
        ] {
            let e = find_item(&lib, path).unwrap_err();
            assert!(!e.contains('\n'), "{e}");
        }
    }

    #[test]
    fn tests_are_found_by_attribute_in_macros_and_behind_path_attributes() {
        let dir = crate_on_disk();
        let lib = dir.path().join("src/lib.rs");
        for path in [
            "tests::inline_test",
            "tests::generated",
            "driver_tests::moved",
        ] {
            find_test(&lib, path).unwrap_or_else(|e| panic!("{path}: {e}"));
        }
        for path in [
            "tests::helper",
            "tests::absent",
            "inline_test",
            "Guard::check",
        ] {
            assert!(find_test(&lib, path).is_err(), "{path} is not a test");
        }
    }

    #[test]
    fn a_missing_module_file_or_unparsable_source_is_a_one_line_error() {
        let dir = crate_on_disk();
        std::fs::write(dir.path().join("src/broken.rs"), "pub mod gone;\nfn x( {").unwrap();
        let e = find_item(&dir.path().join("src/broken.rs"), "x").unwrap_err();
        assert!(e.contains("cannot parse") && !e.contains('\n'), "{e}");
        std::fs::write(dir.path().join("src/gap.rs"), "pub mod gone;\n").unwrap();
        let e = find_item(&dir.path().join("src/gap.rs"), "gone::x").unwrap_err();
        assert!(e.contains("mod gone;") && !e.contains('\n'), "{e}");
    }
}
