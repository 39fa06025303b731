/* Writes the FMU's XML descriptions from the same variable table the binary is compiled with,
 * so the model description can never drift from the code. Linked with the model's sources and
 * glue.c (for the log categories); refuses a table that breaks the rules of model_interface.h.
 *
 *   describe 2 SOURCE...   FMI 2.0 modelDescription.xml (SOURCE files listed for rebuilding)
 *   describe 3             FMI 3.0 modelDescription.xml
 *   describe build SOURCE... [-DNAME=VALUE...]   FMI 3.0 sources/buildDescription.xml
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "glue.h"
#include "model_interface.h"

/* Tells on stderr why the variable table is unusable; returns 1, to count problems. */
static int problem(size_t vr, const char *what) {
    fprintf(stderr, "describe: %s: variable '%s' (value reference %zu) %s\n",
            MODEL.model_identifier, MODEL.variables[vr].name, vr, what);
    return 1;
}

static int check_initial(size_t vr) {
    const Initial initial = MODEL.variables[vr].initial;
    switch (MODEL.variables[vr].causality) {
    case CAUSALITY_INDEPENDENT:
        return initial == INITIAL_NONE ? 0 : problem(vr, "is independent: needs INITIAL_NONE");
    case CAUSALITY_PARAMETER:
    case CAUSALITY_INPUT:
        return initial == INITIAL_EXACT ? 0 : problem(vr, "is a parameter or an input: needs"
                                                          " INITIAL_EXACT");
    case CAUSALITY_OUTPUT:
        return initial == INITIAL_EXACT || initial == INITIAL_CALCULATED
                   ? 0
                   : problem(vr, "is an output: needs INITIAL_EXACT or INITIAL_CALCULATED");
    }
    return problem(vr, "has an unknown causality");
}

/* The rules of model_interface.h; returns the number of broken ones. */
static int check_model(void) {
    int problems = 0;
    size_t n_independent = 0;
    for (size_t vr = 0; vr < MODEL.n_variables; vr++) {
        const VariableInfo *v = &MODEL.variables[vr];
        problems += check_initial(vr);
        if (v->causality == CAUSALITY_INDEPENDENT) {
            n_independent++;
            if (vr != MODEL.time_value_reference) {
                problems += problem(vr, "is independent, but time_value_reference is not it");
            }
        }
        if (v->initial == INITIAL_EXACT && !(v->start >= v->min && v->start <= v->max)) {
            problems += problem(vr, "has a start value outside [min, max]");
        }
    }
    if (n_independent != 1 || MODEL.time_value_reference >= MODEL.n_variables) {
        fprintf(stderr, "describe: %s: needs exactly one independent variable, at"
                " time_value_reference = %zu (found %zu)\n",
                MODEL.model_identifier, MODEL.time_value_reference, n_independent);
        problems++;
    }
    return problems;
}

static void put_escaped(const char *s) {
    for (; *s; s++) {
        switch (*s) {
        case '&': fputs("&amp;", stdout); break;
        case '<': fputs("&lt;", stdout); break;
        case '>': fputs("&gt;", stdout); break;
        case '"': fputs("&quot;", stdout); break;
        default: putchar(*s);
        }
    }
}

/* shortest decimal text that reads back as exactly the same double */
static void put_number(const char *attr, double v) {
    char buf[40];
    for (int prec = 1; prec <= 17; prec++) {
        snprintf(buf, sizeof buf, "%.*g", prec, v);
        if (strtod(buf, NULL) == v) break;
    }
    printf(" %s=\"%s\"", attr, buf);
}

static void put_attr(const char *attr, const char *value) {
    printf(" %s=\"", attr);
    put_escaped(value);
    putchar('"');
}

static const char *causality_name(Causality c) {
    switch (c) {
    case CAUSALITY_INDEPENDENT: return "independent";
    case CAUSALITY_PARAMETER: return "parameter";
    case CAUSALITY_INPUT: return "input";
    case CAUSALITY_OUTPUT: return "output";
    }
    return "local";
}

static void put_variable_attrs(size_t vr, const VariableInfo *v, int fmi3) {
    if (fmi3) {
        put_attr("name", v->name);
        printf(" valueReference=\"%zu\"", vr);
    }
    put_attr("causality", causality_name(v->causality));
    put_attr("variability", v->causality == CAUSALITY_PARAMETER ? "fixed" : "continuous");
    /* FMI allows `initial` on neither inputs (their start is exact) nor the independent variable */
    if (v->causality == CAUSALITY_OUTPUT || v->causality == CAUSALITY_PARAMETER) {
        put_attr("initial", v->initial == INITIAL_CALCULATED ? "calculated" : "exact");
    }
    if (v->description && fmi3) put_attr("description", v->description);
}

static void put_type_attrs(const VariableInfo *v) {
    if (v->unit) put_attr("unit", v->unit);
    if (v->initial == INITIAL_EXACT) put_number("start", v->start); /* FMI: only exact has one */
    if (isfinite(v->min)) put_number("min", v->min);
    if (isfinite(v->max)) put_number("max", v->max);
}

static void put_header(int fmi3) {
    printf("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<fmiModelDescription");
    put_attr("fmiVersion", fmi3 ? "3.0" : "2.0");
    put_attr("modelName", MODEL.model_name);
    put_attr(fmi3 ? "instantiationToken" : "guid", MODEL.instantiation_token);
    put_attr("description", MODEL.description);
    put_attr("generationTool", "CDRLOA fmu_build/tools/describe.c");
    put_attr("variableNamingConvention", "flat");
    if (!fmi3) put_attr("numberOfEventIndicators", "0");
    printf(">\n");
}

static int is_output(size_t vr) { return MODEL.variables[vr].causality == CAUSALITY_OUTPUT; }

/* FMI: the model computes these during initialisation, so importers must ask for them */
static int is_initial_unknown(size_t vr) {
    return is_output(vr) && MODEL.variables[vr].initial == INITIAL_CALCULATED;
}

/* computed by MODEL.evaluate from the inputs set at the same communication point */
static int is_feedthrough(size_t vr) { return MODEL.evaluate && is_initial_unknown(vr); }

/* FMI 2 makes the independent variable optional ("if one variable is defined as
 * independent ..."), and the FMI Library that libcosim and other masters parse with reports
 * one without a start attribute as an error (modelon-community/fmi-library#21, fixed only in
 * 3.0): FMI 2 descriptions leave it out. fmi2GetReal still serves its value reference. */
static int in_fmi2_description(size_t vr) {
    return MODEL.variables[vr].causality != CAUSALITY_INDEPENDENT;
}

/* FMI 2 refers to variables by 1-based position in ModelVariables */
static size_t fmi2_index(size_t vr) {
    size_t index = 0;
    for (size_t i = 0; i <= vr; i++) index += in_fmi2_description(i) ? 1 : 0;
    return index;
}

/* An output's dependencies in the Outputs section: the inputs it follows at a communication
 * point. Without the attribute FMI assumes every known, which stays the (conservative)
 * declaration of the outputs of models without evaluate, such as the vessel's. */
static void put_output_dependencies(size_t vr, int fmi3) {
    if (!is_feedthrough(vr)) return;
    printf(" dependencies=\"");
    const char *separator = "";
    for (size_t in = 0; in < MODEL.n_variables; in++) {
        if (MODEL.variables[in].causality != CAUSALITY_INPUT) continue;
        printf("%s%zu", separator, fmi3 ? in : fmi2_index(in));
        separator = " ";
    }
    putchar('"');
}

static size_t count(int (*selected)(size_t vr)) {
    size_t n = 0;
    for (size_t vr = 0; vr < MODEL.n_variables; vr++) n += selected(vr) ? 1 : 0;
    return n;
}

static void put_units(void) {
    if (MODEL.n_units == 0) return; /* the schema wants at least one Unit in the section */
    printf("  <UnitDefinitions>\n");
    for (size_t i = 0; i < MODEL.n_units; i++) {
        const UnitInfo *u = &MODEL.units[i];
        printf("    <Unit");
        put_attr("name", u->name);
        printf("><BaseUnit");
        if (u->kg) printf(" kg=\"%d\"", u->kg);
        if (u->m) printf(" m=\"%d\"", u->m);
        if (u->s) printf(" s=\"%d\"", u->s);
        if (u->rad) printf(" rad=\"%d\"", u->rad);
        printf("/></Unit>\n");
    }
    printf("  </UnitDefinitions>\n");
}

static void put_common_sections(void) {
    put_units();
    printf("  <LogCategories>\n");
    for (size_t i = 0; i < N_LOG_CATEGORIES; i++) {
        printf("    <Category name=\"%s\"/>\n", GLUE_LOG_CATEGORIES[i]);
    }
    printf("  </LogCategories>\n  <DefaultExperiment startTime=\"0\"");
    if (isfinite(MODEL.default_stop_time) && MODEL.default_stop_time > 0.0) {
        put_number("stopTime", MODEL.default_stop_time);
    }
    put_number("stepSize", MODEL.default_step_size);
    printf("/>\n");
}

static void put_fmi2_unknowns(const char *section, int (*selected)(size_t vr), int outputs) {
    if (count(selected) == 0) return; /* the schema wants at least one Unknown */
    printf("    <%s>\n", section);
    for (size_t vr = 0; vr < MODEL.n_variables; vr++) {
        if (!selected(vr)) continue;
        printf("      <Unknown index=\"%zu\"", fmi2_index(vr));
        if (outputs) put_output_dependencies(vr, 0);
        printf("/>\n");
    }
    printf("    </%s>\n", section);
}

static void put_fmi3_unknowns(const char *element, int (*selected)(size_t vr), int outputs) {
    for (size_t vr = 0; vr < MODEL.n_variables; vr++) {
        if (!selected(vr)) continue;
        printf("    <%s valueReference=\"%zu\"", element, vr);
        if (outputs) put_output_dependencies(vr, 1);
        printf("/>\n");
    }
}

static void describe_fmi2(int n_sources, char **sources) {
    put_header(0);
    printf("  <CoSimulation modelIdentifier=\"%s\" canHandleVariableCommunicationStepSize=\"true\""
           " canBeInstantiatedOnlyOncePerProcess=\"false\" canGetAndSetFMUstate=\"false\""
           " canSerializeFMUstate=\"false\">\n    <SourceFiles>\n",
           MODEL.model_identifier);
    for (int i = 0; i < n_sources; i++) {
        printf("      <File");
        put_attr("name", sources[i]);
        printf("/>\n");
    }
    printf("    </SourceFiles>\n  </CoSimulation>\n");
    put_common_sections();
    printf("  <ModelVariables>\n");
    for (size_t vr = 0; vr < MODEL.n_variables; vr++) {
        const VariableInfo *v = &MODEL.variables[vr];
        if (!in_fmi2_description(vr)) continue;
        printf("    <ScalarVariable");
        put_attr("name", v->name);
        printf(" valueReference=\"%zu\"", vr);
        if (v->description) put_attr("description", v->description);
        put_variable_attrs(vr, v, 0);
        printf(">\n      <Real");
        put_type_attrs(v);
        printf("/>\n    </ScalarVariable>\n");
    }
    printf("  </ModelVariables>\n  <ModelStructure>\n");
    put_fmi2_unknowns("Outputs", is_output, 1);
    put_fmi2_unknowns("InitialUnknowns", is_initial_unknown, 0); /* these depend on all */
    printf("  </ModelStructure>\n</fmiModelDescription>\n");
}

static void describe_fmi3(void) {
    put_header(1);
    printf("  <CoSimulation modelIdentifier=\"%s\" canHandleVariableCommunicationStepSize=\"true\""
           " canBeInstantiatedOnlyOncePerProcess=\"false\" canGetAndSetFMUState=\"false\""
           " canSerializeFMUState=\"false\" providesIntermediateUpdate=\"false\""
           " hasEventMode=\"false\"/>\n",
           MODEL.model_identifier);
    put_common_sections();
    printf("  <ModelVariables>\n");
    for (size_t vr = 0; vr < MODEL.n_variables; vr++) {
        printf("    <Float64");
        put_variable_attrs(vr, &MODEL.variables[vr], 1);
        put_type_attrs(&MODEL.variables[vr]);
        printf("/>\n");
    }
    printf("  </ModelVariables>\n  <ModelStructure>\n");
    put_fmi3_unknowns("Output", is_output, 1);
    put_fmi3_unknowns("InitialUnknown", is_initial_unknown, 0); /* these depend on all */
    printf("  </ModelStructure>\n</fmiModelDescription>\n");
}

/* A "-DNAME" or "-DNAME=VALUE" argument, written so that a rebuild from sources/ defines it. */
static void put_definition(const char *arg) {
    char name[256];
    const char *eq = strchr(arg, '=');
    const size_t len = eq ? (size_t)(eq - arg) : strlen(arg);
    snprintf(name, sizeof name, "%.*s", (int)len, arg);
    printf("      <PreprocessorDefinition");
    put_attr("name", name);
    put_attr("value", eq ? eq + 1 : "1");
    printf("/>\n");
}

static void describe_build(int n_args, char **args) {
    printf("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<fmiBuildDescription fmiVersion=\"3.0\">\n"
           "  <BuildConfiguration modelIdentifier=\"%s\">\n"
           "    <SourceFileSet language=\"C99\">\n",
           MODEL.model_identifier);
    /* the schema wants every SourceFile before the first PreprocessorDefinition */
    for (int i = 0; i < n_args; i++) {
        if (strncmp(args[i], "-D", 2) == 0) continue;
        printf("      <SourceFile");
        put_attr("name", args[i]);
        printf("/>\n");
    }
    for (int i = 0; i < n_args; i++) {
        if (strncmp(args[i], "-D", 2) == 0) put_definition(args[i] + 2);
    }
    printf("    </SourceFileSet>\n  </BuildConfiguration>\n</fmiBuildDescription>\n");
}

int main(int argc, char **argv) {
    if (check_model() != 0) {
        return 1;
    }
    if (argc >= 2 && strcmp(argv[1], "2") == 0) {
        describe_fmi2(argc - 2, argv + 2);
    } else if (argc == 2 && strcmp(argv[1], "3") == 0) {
        describe_fmi3();
    } else if (argc >= 2 && strcmp(argv[1], "build") == 0) {
        describe_build(argc - 2, argv + 2);
    } else {
        fprintf(stderr, "usage: describe 2 SOURCE... | describe 3 |"
                " describe build SOURCE... [-DNAME=VALUE...]\n");
        return 2;
    }
    return ferror(stdout) ? 1 : 0;
}
