/* Writes the FMU's XML descriptions from the same variable table the binary is compiled with,
 * so the model description can never drift from the code.
 *
 *   describe 2 SOURCE...   FMI 2.0 modelDescription.xml (SOURCE files listed for rebuilding)
 *   describe 3             FMI 3.0 modelDescription.xml
 *   describe build SOURCE... FMI 3.0 sources/buildDescription.xml
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "model_interface.h"

static const char *const log_categories[] = {"logStatusWarning", "logStatusDiscard",
                                             "logStatusError", "logStatusFatal", "logAll"};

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
    if (v->causality == CAUSALITY_OUTPUT || v->causality == CAUSALITY_PARAMETER) {
        put_attr("initial", "exact");
    }
    if (v->description && fmi3) put_attr("description", v->description);
}

static void put_type_attrs(const VariableInfo *v) {
    if (v->unit) put_attr("unit", v->unit);
    if (v->causality != CAUSALITY_INDEPENDENT) put_number("start", v->start);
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

static void put_common_sections(void) {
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
    printf("  </UnitDefinitions>\n  <LogCategories>\n");
    for (size_t i = 0; i < sizeof log_categories / sizeof *log_categories; i++) {
        printf("    <Category name=\"%s\"/>\n", log_categories[i]);
    }
    printf("  </LogCategories>\n  <DefaultExperiment startTime=\"0\" stopTime=\"25\"");
    put_number("stepSize", MODEL.default_step_size);
    printf("/>\n");
}

static void describe_fmi2(int n_sources, char **sources) {
    put_header(0);
    printf("  <CoSimulation modelIdentifier=\"%s\" canHandleVariableCommunicationStepSize=\"true\""
           " canBeInstantiatedOnlyOncePerProcess=\"false\" canGetAndSetFMUstate=\"false\""
           " canSerializeFMUstate=\"false\">\n    <SourceFiles>\n",
           MODEL.model_identifier);
    for (int i = 0; i < n_sources; i++) printf("      <File name=\"%s\"/>\n", sources[i]);
    printf("    </SourceFiles>\n  </CoSimulation>\n");
    put_common_sections();
    printf("  <ModelVariables>\n");
    for (size_t vr = 0; vr < MODEL.n_variables; vr++) {
        const VariableInfo *v = &MODEL.variables[vr];
        printf("    <ScalarVariable");
        put_attr("name", v->name);
        printf(" valueReference=\"%zu\"", vr);
        if (v->description) put_attr("description", v->description);
        put_variable_attrs(vr, v, 0);
        printf(">\n      <Real");
        put_type_attrs(v);
        printf("/>\n    </ScalarVariable>\n");
    }
    printf("  </ModelVariables>\n  <ModelStructure>\n    <Outputs>\n");
    for (size_t vr = 0; vr < MODEL.n_variables; vr++) {
        /* FMI 2 refers to variables by 1-based position in ModelVariables */
        if (MODEL.variables[vr].causality == CAUSALITY_OUTPUT) {
            printf("      <Unknown index=\"%zu\"/>\n", vr + 1);
        }
    }
    printf("    </Outputs>\n  </ModelStructure>\n</fmiModelDescription>\n");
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
    for (size_t vr = 0; vr < MODEL.n_variables; vr++) {
        if (MODEL.variables[vr].causality == CAUSALITY_OUTPUT) {
            printf("    <Output valueReference=\"%zu\"/>\n", vr);
        }
    }
    printf("  </ModelStructure>\n</fmiModelDescription>\n");
}

static void describe_build(int n_sources, char **sources) {
    printf("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<fmiBuildDescription fmiVersion=\"3.0\">\n"
           "  <BuildConfiguration modelIdentifier=\"%s\">\n"
           "    <SourceFileSet language=\"C99\">\n",
           MODEL.model_identifier);
    for (int i = 0; i < n_sources; i++) printf("      <SourceFile name=\"%s\"/>\n", sources[i]);
    printf("    </SourceFileSet>\n  </BuildConfiguration>\n</fmiBuildDescription>\n");
}

int main(int argc, char **argv) {
    if (argc >= 2 && strcmp(argv[1], "2") == 0) {
        describe_fmi2(argc - 2, argv + 2);
    } else if (argc == 2 && strcmp(argv[1], "3") == 0) {
        describe_fmi3();
    } else if (argc >= 2 && strcmp(argv[1], "build") == 0) {
        describe_build(argc - 2, argv + 2);
    } else {
        fprintf(stderr, "usage: describe 2 SOURCE... | describe 3 | describe build SOURCE...\n");
        return 2;
    }
    return ferror(stdout) ? 1 : 0;
}
