"""runs.machine tells apart CPUs that share a model name (two "AMD EPYC" VMs, one without
AVX-512), from /proc/cpuinfo's text."""

from __future__ import annotations

from difftetris_cli.runs import machine as MC


def cpuinfo(name: str, family: int, model: int, flags: str, vendor: str = "AuthenticAMD",
            processors: int = 2) -> str:
    one = (f"processor\t: {{i}}\nvendor_id\t: {vendor}\ncpu family\t: {family}\n"
           f"model\t\t: {model}\nmodel name\t: {name}\nflags\t\t: {flags}\n\n")
    return "".join(one.format(i=i) for i in range(processors))


ZEN3 = cpuinfo("AMD EPYC", 25, 1, "fpu sse2 avx fma avx2 sha_ni vaes")
ZEN4 = cpuinfo("AMD EPYC", 25, 17, "fpu avx fma avx2 avx512f avx512dq avx512_bf16 avx512vl")
SPR = cpuinfo("Intel(R) Xeon(R) Platinum 8480+", 6, 143,
              "avx fma avx2 avx512f avx512_bf16 amx_bf16 amx_tile amx_int8",
              vendor="GenuineIntel")


def test_same_model_name_different_cpus():
    z3, z4 = MC.cpu_info(ZEN3), MC.cpu_info(ZEN4)
    assert z3["cpu"] == z4["cpu"] == "AMD EPYC"
    assert (z3["family"], z3["model"]) == (25, 1) and (z4["family"], z4["model"]) == (25, 17)
    assert z3["isa"] == ["avx2", "fma"]
    assert z4["isa"] == ["avx2", "fma", "avx512f", "avx512_bf16"]
    assert MC.cpu_label(z3) == "AMD EPYC (family 25 model 1; avx2 fma; no AVX-512, no AMX)"
    assert MC.cpu_label(z4) == "AMD EPYC (family 25 model 17; avx2 fma avx512f avx512_bf16; no AMX)"
    assert MC.cpu_label(z3) != MC.cpu_label(z4)


def test_amx_and_vendor():
    info = MC.cpu_info(SPR)
    assert info["vendor"] == "GenuineIntel" and info["isa"][-2:] == ["amx_tile", "amx_bf16"]
    assert MC.cpu_label(info) == ("Intel(R) Xeon(R) Platinum 8480+ (family 6 model 143; "
                                  "avx2 fma avx512f avx512_bf16 amx_tile amx_bf16)")


def test_only_the_first_processor_is_read_and_missing_fields_are_none():
    mixed = ZEN3 + cpuinfo("Other", 1, 2, "avx512f")
    assert MC.cpu_info(mixed)["isa"] == ["avx2", "fma"]
    bare = MC.cpu_info("")
    assert bare["family"] is None and bare["model"] is None and bare["isa"] == []
    assert bare["cpu"]  # platform's word, never empty
    assert MC.cpu_label(bare).endswith("(no AVX2; no AVX-512, no AMX)")


def test_this_machine_has_a_label():
    label = MC.cpu_label()
    assert label.startswith(MC.cpu_info()["cpu"])
    assert "(" in label
