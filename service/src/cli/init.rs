use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use didsee_model::convert::{init_from_sd2, PromptTokens, TokenIds};

#[derive(Args, Debug)]
pub struct InitArgs {
    /// A stock SD2 folder in diffusers layout (unet/, vae/, scheduler/, text_encoder/).
    sd2_dir: PathBuf,
    /// Where to write the DidSee-shaped folder.
    out_dir: PathBuf,
    /// Empty-prompt convention: 2 ([BOS, EOS]: Marigold, Lotus) or 77 (padded: E2E-FT).
    #[arg(long, default_value_t = 2)]
    prompt_tokens: usize,
    /// Tokenizer ids (SD2 / OpenCLIP: BOS 49406, EOS 49407, pad 0).
    #[arg(long, default_value_t = 49406)]
    bos_id: u32,
    #[arg(long, default_value_t = 49407)]
    eos_id: u32,
    #[arg(long, default_value_t = 0)]
    pad_id: u32,
    /// Seed of the new class embedding's initialisation.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(a: InitArgs) -> Result<()> {
    let tokens = match a.prompt_tokens {
        2 => PromptTokens::Two,
        77 => PromptTokens::Full,
        n => bail!("--prompt-tokens {n}: allowed 2 or 77"),
    };
    if a.out_dir.exists() && a.out_dir.read_dir()?.next().is_some() {
        bail!(
            "{}: exists and is not empty; pick a new folder",
            a.out_dir.display()
        );
    }
    let ids = TokenIds {
        bos: a.bos_id,
        eos: a.eos_id,
        pad: a.pad_id,
    };
    let r = init_from_sd2(&a.sd2_dir, &a.out_dir, tokens, ids, a.seed)?;
    println!(
        "wrote {}: conv_in {:?} -> {:?}, empty-prompt embedding {:?}",
        a.out_dir.display(),
        r.conv_in.0,
        r.conv_in.1,
        r.embedding_shape
    );
    Ok(())
}
