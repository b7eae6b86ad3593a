from singer.pipeline.host import cpu_description

X86 = ("processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse avx2 fma avx512f avx512_bf16\n\n"
       "processor\t: 1\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse avx2 fma avx512f avx512_bf16\n")
ARM = "processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd aes sha2 sve bf16\nCPU part\t: 0xd40\n"


def test_x86_model_and_the_extensions_that_matter():
    assert cpu_description(X86) == {"model": "AMD EPYC", "flags": ["avx2", "fma", "avx512f", "avx512_bf16"]}


def test_x86_without_any_of_them_lists_none():
    assert cpu_description("model name\t: Old\nflags\t\t: fpu sse sse2\n")["flags"] == []


def test_arm_features_and_a_machine_type_for_the_model():
    arm = cpu_description(ARM)
    assert arm["flags"] == ["asimd", "sve", "bf16"]
    assert arm["model"]  # no model line: the machine type instead


def test_no_cpuinfo_means_unknown_flags_not_none_of_them():
    assert cpu_description("")["flags"] is None
