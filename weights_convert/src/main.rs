//! `weights_convert --model NAME [--contract FILE.tsv] INPUT.pth OUTPUT.safetensors`

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use weights_convert::{convert_with, Model, ReadOptions};

#[derive(Parser)]
#[command(
    name = "weights_convert",
    version,
    about = "Convert a PointPillars / Faster R-CNN / Frustum PointNet .pth checkpoint to \
             safetensors, checking every key and shape; pickled code is never executed"
)]
struct Args {
    /// Which model the checkpoint is for (--help describes each).
    #[arg(long, value_name = "NAME", value_parser = parse_model, help = model_help(),
          long_help = model_long_help())]
    model: Model,
    /// Expected keys and shapes (`key<TAB>[d0, d1, ...]` lines) instead of the built-in list,
    /// e.g. for a reduced test variant of the model.
    #[arg(long, value_name = "FILE.tsv")]
    contract: Option<PathBuf>,
    /// Accept this global (`module.name`) as an inert placeholder in meta (never called).
    #[arg(long, value_name = "MODULE.NAME")]
    allow_inert: Vec<String>,
    /// The PyTorch checkpoint.
    input: PathBuf,
    /// The safetensors file to write (atomically).
    output: PathBuf,
}

/// `--model`'s short help: the names, and the aliases.
fn model_help() -> String {
    let names: Vec<String> = Model::ALL
        .iter()
        .map(|m| match m.aliases() {
            [] => m.cli_name().to_string(),
            a => format!("{} (alias {})", m.cli_name(), a.join(", ")),
        })
        .collect();
    format!("Which model the checkpoint is for: {}", names.join(" | "))
}

/// `--model`'s long help: one model a line, with what it is.
fn model_long_help() -> String {
    let mut s = String::from("Which model the checkpoint is for:");
    for m in Model::ALL {
        s.push_str(&format!("\n  {}: {}", m.cli_name(), m.description()));
        for a in m.aliases() {
            s.push_str(&format!(
                "\n  {a}: alias of {} (its former name), still accepted",
                m.cli_name()
            ));
        }
    }
    s
}

fn parse_model(s: &str) -> Result<Model, String> {
    Model::from_cli_name(s).ok_or_else(|| {
        let names: Vec<&str> = Model::ALL.iter().map(|m| m.cli_name()).collect();
        let aliases: Vec<String> = Model::ALL
            .iter()
            .flat_map(|m| {
                m.aliases()
                    .iter()
                    .map(move |a| format!("{a} for {}", m.cli_name()))
            })
            .collect();
        format!(
            "unknown model {s:?}; one of: {} (alias {})",
            names.join(", "),
            aliases.join(", ")
        )
    })
}

fn main() -> ExitCode {
    let args = Args::parse();
    let contract = match &args.contract {
        Some(p) => args.model.contract_from_file(p),
        None => Ok(args.model.contract()),
    };
    let result = contract.and_then(|c| {
        convert_with(
            &args.input,
            &c,
            &args.output,
            &ReadOptions {
                extra_inert_globals: args.allow_inert.clone(),
                ..Default::default()
            },
        )
    });
    match result {
        Ok(summary) => {
            println!("{summary}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("weights_convert: error: {e}");
            ExitCode::FAILURE
        }
    }
}
